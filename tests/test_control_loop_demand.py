"""service.control.loop: what the mission's ControlDemand asks of a tick beyond a plan
(controlled subset, vehicle obstacles, watched vehicles, phase speed limit, safe holds)."""

from dataclasses import replace
from typing import ClassVar

import numpy as np
from test_control_loop import FakeFleet, ScriptedSolver

from service.control.loop import ControlDemand, ControlLoop, LoopDeps, LoopHooks, LoopSettings
from service.control.obstacles import ObstacleStore, vehicle_record
from service.control.solver import SolverWorker
from service.mission.plan import build_hold_plan, build_takeoff_plan
from service.mpc import MPCConfig


class Recorder(ScriptedSolver):
    seen: ClassVar[list] = []

    def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None):
        Recorder.seen.append((x0.shape[0], tuple(o.id for o in obstacles)))
        return super().solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm)


def loop_with(demand_of, n=3, fleet=None):
    import threading

    fleet = fleet or FakeFleet(n)
    release = threading.Event()
    configs = []

    def factory(c, f):
        configs.append(c)
        return Recorder(c, f, [], release)

    worker = SolverWorker(factory)
    events = []
    loop = ControlLoop(
        LoopDeps(fleet=fleet, demand=demand_of(fleet), obstacles=ObstacleStore(),
                 mpc_config=lambda: MPCConfig(horizon=6, control_horizon=3), worker=worker),
        LoopSettings(tick_hz=10.0, time_scale=1.0, deadline_fraction=0.5),
        LoopHooks(on_event=lambda kind, msg, level, v: events.append((kind, msg))))
    return loop, fleet, worker, events, configs


def hold_plan(fleet):
    positions = np.array([s.position for s in fleet.states.values()])
    return build_hold_plan(build_takeoff_plan(tuple(fleet.states), positions, 5.0, 1.0),
                           positions.mean(axis=0))


async def test_only_controlled_vehicles_are_solved_others_are_obstacles_and_scored():
    Recorder.seen = []

    def demand_of(fleet):
        plan = hold_plan(fleet)
        st = fleet.states[3]
        obstacle = vehicle_record(3, st.position, st.velocity, 0.8, 0.0, 0.0, "released")
        return lambda t, s: ControlDemand(plan=plan, send=frozenset({1, 2, 3}),
                                          controlled=frozenset({1, 2}), obstacles=(obstacle,),
                                          watch=(3,), v_max=1.0)

    loop, fleet, worker, _events, configs = loop_with(demand_of)
    try:
        report = await loop.step()
        assert report.sysids == (1, 2)
        assert {s for s, _ in fleet.sent} == {1, 2}            # nothing to the released one
        assert "released-3" in [o.id for o in report.obstacles]
        assert configs[-1].limits.v_max == 1.0                  # the phase's speed limit
        # Vehicle 3 still counts as a body: 5 m from vehicle 2.
        assert loop.metrics.min_separation_m == 5.0
    finally:
        worker.close()


async def test_watched_vehicles_are_scored_with_no_plan_while_autopilots_land():
    def demand_of(fleet):
        return lambda t, s: ControlDemand(watch=(1, 2, 3))

    fleet = FakeFleet(3)
    fleet.states[2] = replace(fleet.states[2], position=(0.0, 0.1, -5.1))   # onto vehicle 1
    loop, fleet, worker, events, _ = loop_with(demand_of, fleet=fleet)
    try:
        await loop.step()
        assert loop.metrics.collisions == 1
        assert loop.metrics.min_separation_m < 0.6
        assert any(k == "collision" for k, _ in events)
    finally:
        worker.close()


async def test_a_hold_that_cannot_be_sent_is_reported_not_raised():
    class NoFrame(FakeFleet):
        def send_position_hold(self, sysid, pos):
            raise RuntimeError(f"vehicle {sysid}: offset between its local frame and the "
                               "fleet frame not known yet")

    def demand_of(fleet):
        return lambda t, s: ControlDemand(hold={1: (0.0, 0.0, -5.0)})

    loop, _fleet, worker, events, _ = loop_with(demand_of, fleet=NoFrame(1))
    try:
        await loop.step()
        await loop.step()
        assert loop.metrics.ticks == 2
        assert any("no position hold sent" in msg for _, msg in events)
    finally:
        worker.close()
