"""service.control.report: the formation error against the held heading, the safety scores."""

import numpy as np

from service.control.demand import ControlDemand
from service.control.metrics import LoopMetrics
from service.control.report import FormationError, score_safety, silent_positions, watched
from service.control.request import SetupCache
from service.mission.plan import build_hold_plan, build_takeoff_plan
from service.mpc import MPCConfig, desired_states
from service.reference import reference_window


class P:
    def __init__(self, sysid, position):
        self.sysid, self.position, self.velocity, self.lost = sysid, position, (0, 0, 0), False


def test_on_formation_the_error_is_zero_and_off_it_the_mean_distance():
    cache = SetupCache(0.1)
    cfg = cache.config(MPCConfig(horizon=6, control_horizon=3), None)
    pos = np.array([[0.0, 0.0, -5.0], [0.0, 4.0, -5.0]])
    plan = build_hold_plan(build_takeoff_plan((1, 2), pos, 5.0, 1.0), pos.mean(axis=0))
    setup = cache.setup(cfg, plan, (1, 2))
    _, ref_vel = reference_window(plan.reference, 1.0, cfg.dt, cfg.horizon)
    fix_pos, fix_vel = reference_window(plan.reference, 1.0, cfg.dt, 0)
    on = desired_states(setup.formation, fix_pos, fix_vel)[0, :, :3]
    err = FormationError()
    assert err.update(setup, plan, 1.0, ref_vel, [0.0, 0.0], on) < 1e-9
    off = on + np.array([0.0, 0.0, 0.5])
    assert abs(err.update(setup, plan, 1.0, ref_vel, [0.0, 0.0], off) - 0.5) < 1e-9


def test_watched_and_silent_vehicles_are_scored_and_collisions_reported():
    metrics = LoopMetrics(tick_hz=10.0, deadline_ms=80.0)
    states = {1: P(1, (0.0, 0.0, -5.0)), 2: P(2, (0.0, 0.2, -5.0)), 3: P(3, None)}
    ids, positions = watched(ControlDemand(watch=(1, 2, 3)), states)
    assert ids == (1, 2) and positions.shape == (2, 3)
    said = []
    score_safety(metrics, ids, positions, [], None, said.append)
    assert metrics.collisions == 1 and said and "1" in said[0]
    assert silent_positions(ControlDemand(watch=(2, 3)), states, (1,)) == {2: (0.0, 0.2, -5.0)}
