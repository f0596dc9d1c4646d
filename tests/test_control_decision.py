"""service.control.decision: fresh plan, shifted previous plan, or braking; never NaN."""

import numpy as np
import pytest

from service.control.decision import decide
from service.mpc import Limits, MPCResult

K, N, DT = 5, 2, 0.1
LIM = Limits(a_max=3.0)
X0 = np.array([[0, 0, -5, 1.0, 0, 0], [3, 0, -5, -2.0, 0.5, 0]], float)


def result(u0: float = 1.0, success: bool = True, nan: bool = False) -> MPCResult:
    u = np.zeros((K, N, 3))
    for s in range(K):
        u[s, :, 0] = u0 + s          # distinguishable steps
    if nan:
        u[0, 0, 0] = np.nan
    x = np.zeros((K + 1, N, 6))
    x[0] = X0
    for s in range(K):
        x[s + 1, :, 3:] = x[s, :, 3:] + u[s] * DT
        x[s + 1, :, :3] = x[s, :, :3] + x[s, :, 3:] * DT
    return MPCResult(success, "ok" if success else "infeasible", "test", u, x, 0.0, 0.01, 0.0,
                     3, 0, 1, dt=DT)


def call(res, *, late=False, error=None, previous=None, age=0, max_age=3):
    return decide(res, late=late, error=error, previous=previous, x0=X0, limits=LIM, dt=DT,
                  previous_age=age, max_age=max_age)


def test_fresh_solve_sends_its_first_input():
    d = call(result(1.0))
    assert d.source == "solve" and d.age == 0
    np.testing.assert_allclose(d.inputs[:, 0], [1.0, 1.0])


def test_late_solve_uses_previous_plan_shifted_one_step():
    prev = result(1.0)
    d = call(None, late=True, previous=prev)
    assert d.source == "shifted" and d.age == 1
    np.testing.assert_allclose(d.inputs[:, 0], [2.0, 2.0])   # step 1 of the previous plan
    d2 = call(None, late=True, previous=d.plan, age=d.age)
    np.testing.assert_allclose(d2.inputs[:, 0], [3.0, 3.0])  # clipped at a_max = 3


def test_late_without_previous_plan_brakes():
    d = call(None, late=True)
    assert d.source == "brake"
    np.testing.assert_allclose(d.inputs, np.clip(-X0[:, 3:] / DT, -3, 3))


def test_plan_is_never_shifted_beyond_max_age_or_its_horizon():
    assert call(None, late=True, previous=result(), age=2, max_age=3).source == "shifted"
    assert call(None, late=True, previous=result(), age=3, max_age=3).source == "brake"
    assert call(None, late=True, previous=result(), age=K - 1, max_age=50).source == "brake"


def test_failures_shift_the_last_good_plan_then_brake():
    d = call(result(success=False), previous=result(0.5))
    sources = [d.source]
    while d.source == "shifted":
        d = call(result(success=False), previous=d.plan, age=d.age)
        sources.append(d.source)
    assert sources == ["shifted"] * 3 + ["brake"]
    assert "braking" in d.reason and "infeasible" in d.reason


def test_exception_from_solver_brakes_without_previous():
    d = call(None, error="RuntimeError: boom")
    assert d.source == "brake" and "boom" in d.reason


@pytest.mark.parametrize("source", ["fresh", "previous"])
def test_nan_plans_are_never_sent(source):
    bad = result(nan=True)
    d = call(bad) if source == "fresh" else call(None, late=True, previous=bad)
    assert d.source == "brake"
    assert np.all(np.isfinite(d.inputs))


def test_inputs_are_clipped_to_the_box():
    d = call(result(10.0))
    assert np.all(np.abs(d.inputs) <= LIM.a_max)


def test_shifted_plan_into_an_obstacle_known_now_brakes_instead():
    """A late solve's fallback plan was made without the obstacle that appeared since (a
    vehicle just lost ahead): it is checked against the obstacles as known now."""
    from service.mpc import Cylinder

    prev = result(1.0)
    path = np.asarray(prev.x)[2:, 0, :2]              # where drone 0 will be in 2.. steps
    ahead = Cylinder("lost-9", (float(path[-1, 0]) + 0.2, float(path[-1, 1])), 0.3)
    far = Cylinder("far", (50.0, 50.0), 1.0)
    kwargs = dict(late=True, error=None, previous=prev, x0=X0, limits=LIM, dt=DT, max_age=3)
    assert decide(None, **kwargs, obstacles=[far], clear_m=0.3).source == "shifted"
    d = decide(None, **kwargs, obstacles=[far, ahead], clear_m=0.3)
    assert d.source == "brake" and "obstacle known now" in d.reason
    # A moving obstacle is checked where it will be, not where it is.
    coming = Cylinder("crosser", (float(path[-1, 0]), float(path[-1, 1]) - 3.0), 0.3,
                      velocity=(0.0, 3.0 / (DT * (K - 1))))
    assert decide(None, **kwargs, obstacles=[coming], clear_m=0.3).source == "brake"


def test_a_distributed_plan_with_braking_vehicles_is_flown_whole() -> None:
    import dataclasses

    res = dataclasses.replace(result(0.5, success=False), braked=(1,))
    d = call(res, previous=result(2.0))
    assert d.source == "solve" and d.plan is res and "[1]" in d.reason
    np.testing.assert_allclose(d.inputs, res.u[0])


class Scripted:
    """A solver flying a fixed, state-dependent plan; per call (script): ok | fail | nan |
    refuse (ObstacleError). Records the states it was given (the tick's measured state)."""

    def __init__(self, config, formation, script):
        self.k, self.dt = config.horizon, config.dt
        self.n = formation.offsets.shape[0]
        self.script = script            # shared with the test, which feeds it
        self.seen: list[np.ndarray] = []

    def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None):
        from service.mpc import ObstacleError

        self.seen.append(np.array(x0, float))
        what = self.script.pop(0) if self.script else "ok"
        if what == "refuse":
            raise ObstacleError("drone 0 starts inside obstacle 'x'")
        u = np.zeros((self.k, self.n, 3))
        for s in range(self.k):
            u[s] = [0.3 - 0.05 * s, -0.2 + 0.04 * s, 0.1]   # steps told apart
        u -= 0.5 * np.asarray(x0)[:, 3:][None] * 0.2       # and states
        if what == "nan":
            u[0, 0, 0] = np.nan
        x = np.empty((self.k + 1, self.n, 6))
        x[0] = x0
        for s in range(self.k):
            x[s + 1, :, :3] = x[s, :, :3] + self.dt * x[s, :, 3:] + 0.5 * self.dt**2 * u[s]
            x[s + 1, :, 3:] = x[s, :, 3:] + self.dt * u[s]
        return MPCResult(what != "fail", what, "scripted", u, x, 0.0, 0.001, 0.0, 1, 0, 0,
                         dt=self.dt)

    def reset(self):
        pass


SCRIPT = ["ok", "ok", "fail", "nan", "ok", "fail", "fail", "fail", "fail", "fail", "ok",
          "refuse", "late", "ok", "late", "late", "fail", "late", "fail", "ok"]


async def test_the_loop_and_simulate_fly_the_same_commands_for_the_same_failures():
    """One policy: the same sequence of failed (and, live, late) solves gives the same
    commands in ``formation-gcs simulate`` and in the live loop (a late solve falls back as a
    failed one does), shifted plans and braking included."""
    from dataclasses import replace

    from test_control_loop import FakeFleet, State

    from service.control.loop import ControlDemand, ControlLoop, LoopDeps, LoopSettings
    from service.control.obstacles import ObstacleStore
    from service.control.solver import SolverWorker
    from service.mission.plan import build_hold_plan, build_takeoff_plan
    from service.scenario import load_scenario
    from service.simulation import simulate

    base = load_scenario("case1")
    cfg = replace(base.mpc, control_horizon=3)
    ticks = len(SCRIPT)
    scenario = replace(base, mpc=cfg, obstacles=(), duration_s=ticks * cfg.dt)
    sim_script = ["fail" if w == "late" else w for w in SCRIPT]
    offline = Scripted(cfg, scenario.formation, sim_script)
    sim = simulate(scenario, controller=offline)
    assert sim.fallbacks.count("shifted") >= 4 and sim.fallbacks.count("braking") >= 3

    n = scenario.n_drones
    fleet = FakeFleet(0)
    live_script: list[str] = []
    worker = SolverWorker(lambda c, f: Scripted(c, f, live_script))
    sysids = tuple(range(1, n + 1))
    plan = build_hold_plan(build_takeoff_plan(sysids, sim.states[0, :, :3], 5.0, 1.0),
                           sim.states[0, :, :3].mean(axis=0))
    demand = ControlDemand(plan=plan, send=frozenset(sysids))
    # A slow wall clock (time scale 0.1): a deadline no loaded machine misses by accident.
    loop = ControlLoop(LoopDeps(fleet=fleet, demand=lambda t, s: demand,
                                obstacles=ObstacleStore(), mpc_config=lambda: cfg,
                                worker=worker, delay_compensation=lambda: False,
                                state_estimation=lambda: False),
                       LoopSettings(tick_hz=1.0 / cfg.dt, time_scale=0.1))
    solve = worker.solve

    async def scripted_deadline(req, deadline_s):
        if SCRIPT[k] == "late":
            return None                       # missed its deadline (and nothing is running)
        live_script[:] = [SCRIPT[k]]
        return await solve(req, deadline_s)

    worker.solve = scripted_deadline
    sources = {"none": "solve", "shifted": "shifted", "braking": "brake"}
    try:
        for k in range(ticks):
            x = offline.seen[k]                  # what simulate measured at tick k
            fleet.states = {s: State(s, tuple(x[i, :3]), tuple(x[i, 3:]))
                            for i, s in enumerate(sysids)}
            fleet.sent.clear()
            report = await loop.step()
            assert report.source == sources[sim.fallbacks[k]], (k, SCRIPT[k])
            sent = np.array([a for _, a in sorted(fleet.sent)])
            np.testing.assert_allclose(sent, sim.inputs[k], atol=1e-12, err_msg=f"tick {k}")
    finally:
        worker.close()
