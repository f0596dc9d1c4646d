"""service.control.decision: fresh plan, shifted previous plan, or braking; never NaN."""

import numpy as np
import pytest

from service.control.decision import BRAKING_PATH, HOLDING_STOP, decide, plan_check
from service.mpc import Limits, MPCResult, shifted_plan
from service.mpc.fallback import BrakingPlan

K, N, DT = 10, 2, 0.1
LIM = Limits(a_max=3.0)
X0 = np.array([[0, 0, -5, 1.0, 0, 0], [3, 0, -5, -1.0, 0.5, 0]], float)


def result(u0: float = 1.0, success: bool = True, nan: bool = False) -> MPCResult:
    u = np.zeros((K, N, 3))
    for s in range(K):
        u[s, :, 0] = 0.1 * (u0 + s)          # distinguishable steps
    if nan:
        u[0, 0, 0] = np.nan
    x = np.zeros((K + 1, N, 6))
    x[0] = X0
    for s in range(K):
        x[s + 1, :, 3:] = x[s, :, 3:] + u[s] * DT
        x[s + 1, :, :3] = x[s, :, :3] + x[s, :, 3:] * DT
    return MPCResult(success, "ok" if success else "infeasible", "test", u, x, 0.0, 0.01, 0.0,
                     3, 0, 1, dt=DT)


def call(res, *, late=False, error=None, previous=None, age=0, max_age=3, tracking=(0.0, 0.0)):
    # No feedback toward the plan's states unless a test asks for it: the inputs are then the
    # plan's own.
    return decide(res, late=late, error=error, previous=previous, x0=X0, limits=LIM, dt=DT,
                  previous_age=age, max_age=max_age, tracking=tracking)


def test_fresh_solve_sends_its_first_input():
    d = call(result(1.0))
    assert d.source == "solve" and d.age == 0
    np.testing.assert_allclose(d.inputs[:, 0], [0.1, 0.1])


def test_late_solve_uses_previous_plan_shifted_one_step():
    prev = result(1.0)
    d = call(None, late=True, previous=prev)
    assert d.source == "shifted" and d.age == 1
    np.testing.assert_allclose(d.inputs[:, 0], [0.2, 0.2])   # step 1 of the previous plan
    d2 = call(None, late=True, previous=d.plan, age=d.age)
    np.testing.assert_allclose(d2.inputs[:, 0], [0.3, 0.3])


def test_a_late_tick_flies_the_plan_at_the_time_that_has_passed():
    """In a loop whose ticks come late, the previous plan is shifted by the plan steps that
    have passed since it was flown (the last tick period), not by one per tick: the inputs are
    those of the plan's step for now, and the age counts those steps against max_age."""
    prev = result(1.0)
    d = decide(None, late=True, error=None, previous=prev, x0=X0, limits=LIM, dt=DT,
               previous_age=0, max_age=5, tracking=(0.0, 0.0), hold_s=0.3)
    assert d.source == "shifted" and d.age == 3
    np.testing.assert_allclose(d.inputs[:, 0], [0.4, 0.4])   # step 3 of the previous plan
    three = shifted_plan(shifted_plan(shifted_plan(prev)))
    np.testing.assert_allclose(d.plan.x, three.x)
    # Two more such ticks would pass max_age: the fleet brakes along the path instead.
    d2 = decide(None, late=True, error=None, previous=d.plan, x0=X0, limits=LIM, dt=DT,
                previous_age=d.age, max_age=5, tracking=(0.0, 0.0), hold_s=0.3)
    assert d2.source == "brake" and BRAKING_PATH in d2.reason
    # At the tick rate (or a little late) it is one step, as before.
    for hold in (None, 0.1, 0.14):
        d3 = decide(None, late=True, error=None, previous=prev, x0=X0, limits=LIM, dt=DT,
                    previous_age=0, max_age=5, tracking=(0.0, 0.0), hold_s=hold)
        assert d3.age == 1


def test_late_without_previous_plan_brakes():
    d = call(None, late=True)
    assert d.source == "brake"
    np.testing.assert_allclose(d.inputs, np.clip(-X0[:, 3:] / DT, -3, 3))


def test_per_axis_braking_held_longer_than_a_step_still_slows_the_vehicle_down():
    # A starved loop holds each input for its tick period (0.4 s here, 4 steps). Braking
    # deadbeat over dt flips the velocity from +0.3 to -0.9 m/s and back, at +-a_max for ever
    # (live swarm64: +-3 m/s^2 on the stubs' velocity noise); over the hold it comes to rest.
    hold = 0.4
    x = np.array([[0.0, 0.0, -5.0, 0.3, -0.2, 0.1]])

    def fly(hold_s):
        v = x[:, 3:].copy()
        speeds = []
        for _ in range(6):
            state = np.concatenate([x[:, :3], v], axis=1)
            d = decide(None, late=True, error=None, previous=None, x0=state, limits=LIM, dt=DT,
                       hold_s=hold_s)
            assert d.source == "brake"
            v = v + d.inputs * hold                  # the input held for the whole period
            speeds.append(float(np.abs(v).max()))
        return speeds

    assert fly(hold) == pytest.approx([0.0] * 6, abs=1e-9)
    flipped = fly(None)                              # deadbeat over dt, held 4 dt
    assert flipped[0] == pytest.approx(0.9) and min(flipped) >= 0.3 - 1e-9  # never at rest
    # Held for one step (a loop that keeps up), the braking is deadbeat as before.
    d = decide(None, late=True, error=None, previous=None, x0=X0, limits=LIM, dt=DT, hold_s=0.1)
    np.testing.assert_allclose(d.inputs, np.clip(-X0[:, 3:] / DT, -3, 3))


def test_plan_is_never_shifted_beyond_max_age_or_its_horizon():
    assert call(None, late=True, previous=result(), age=2, max_age=3).source == "shifted"
    assert call(None, late=True, previous=result(), age=3, max_age=3).source == "brake"
    assert call(None, late=True, previous=result(), age=K - 1, max_age=50).source == "brake"


def test_failures_shift_the_last_good_plan_then_brake_along_its_path():
    d = call(result(success=False), previous=result(0.5))
    sources = [d.source]
    while d.source == "shifted":
        d = call(result(success=False), previous=d.plan, age=d.age)
        sources.append(d.source)
    assert sources == ["shifted"] * 3 + ["brake"]
    assert BRAKING_PATH in d.reason and "infeasible" in d.reason
    assert isinstance(d.plan, BrakingPlan)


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
    # Braking along the path stops short of it (half the plan's remaining time)...
    assert d.source == "brake" and BRAKING_PATH in d.reason
    assert isinstance(d.plan, BrakingPlan)
    # ... one right ahead leaves nothing of the plan to fly.
    right = Cylinder("lost-8", (float(path[0, 0]) + 0.2, float(path[0, 1])), 0.3)
    d = decide(None, **kwargs, obstacles=[far, right], clear_m=0.3)
    assert d.source == "brake" and "obstacle known now" in d.reason and d.plan is None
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


def test_braking_along_the_path_goes_on_to_rest_and_holds_the_stopping_point():
    d = call(result(success=False), previous=result(0.5), age=3)      # past max_age: brake
    assert d.source == "brake" and isinstance(d.plan, BrakingPlan) and BRAKING_PATH in d.reason
    seen = [d]
    for _ in range(2 * K):
        d = call(None, late=True, previous=d.plan, age=d.age)
        seen.append(d)
    assert all(s.source == "brake" and isinstance(s.plan, BrakingPlan) for s in seen)
    assert HOLDING_STOP in seen[-1].reason
    assert all(np.all(np.isfinite(s.inputs)) and np.all(np.abs(s.inputs) <= LIM.a_max)
               for s in seen)
    np.testing.assert_array_equal(seen[-1].inputs, 0.0)
    np.testing.assert_array_equal(seen[-1].plan.x[0, :, 3:], 0.0)


def test_a_fresh_solve_ends_braking_along_the_path():
    d = call(None, late=True, previous=result(0.5), age=3)
    assert isinstance(d.plan, BrakingPlan)
    fresh = call(result(1.0), previous=d.plan, age=d.age)
    assert fresh.source == "solve" and fresh.age == 0 and not isinstance(fresh.plan, BrakingPlan)


def test_shifting_stops_while_braking_along_the_path_still_fits_the_box():
    """Fast plans: the shifted plan is flown only while braking along its path from the next
    tick would add at most BRAKING_SHARE of a_max; after that the fleet brakes."""
    from service.control.decision import BRAKING_SHARE
    from service.mpc.fallback import path_braking_plan

    fast = np.array(X0)
    fast[:, 3] = [2.0, -2.0]
    prev = result(0.0)
    u = np.zeros_like(prev.u)
    x = np.zeros_like(prev.x)
    x[0] = fast
    for s in range(K):
        x[s + 1, :, :3] = x[s, :, :3] + x[s, :, 3:] * DT
        x[s + 1, :, 3:] = x[s, :, 3:]
    prev = MPCResult(True, "ok", "test", u, x, 0.0, 0.01, 0.0, 3, 0, 1, dt=DT)
    d = decide(None, late=True, error=None, previous=prev, x0=fast, limits=LIM, dt=DT,
               max_age=K, tracking=(0.0, 0.0))
    ages = []
    while d.source == "shifted":
        ages.append(d.age)
        d = decide(None, late=True, error=None, previous=d.plan, previous_age=d.age,
                   x0=fast, limits=LIM, dt=DT, max_age=K, tracking=(0.0, 0.0))
    assert d.source == "brake" and isinstance(d.plan, BrakingPlan)
    assert 0 < len(ages) < K - 2
    assert float(np.max(np.abs(d.plan.u))) <= LIM.a_max     # the largest per-axis input
    later = path_braking_plan(prev, start=len(ages) + 2, solved_steps=K)
    assert later is None or later.decel_m_s2 > BRAKING_SHARE * LIM.a_max


def test_tracking_pulls_the_vehicles_onto_the_fallback_plans_states():
    prev = result(0.0)
    plan_now = np.asarray(prev.x)[1]
    off = np.array(plan_now)
    off[:, 0] -= 0.2                                   # both 0.2 m behind their plan
    d = decide(None, late=True, error=None, previous=prev, x0=off, limits=LIM, dt=DT)
    assert d.source == "shifted"
    assert np.all(d.inputs[:, 0] > np.asarray(d.plan.u)[0, :, 0])   # accelerate to catch up
    on = decide(None, late=True, error=None, previous=prev, x0=plan_now, limits=LIM, dt=DT)
    np.testing.assert_allclose(on.inputs, np.asarray(on.plan.u)[0], atol=1e-12)


def _cut_short(separation: float, success: bool = True) -> MPCResult:
    """A plan the solver ran out of time on: two drones ``separation`` apart at step 3."""
    import dataclasses

    res = result(1.0)
    x = np.array(res.x)
    x[3, 1, :3] = x[3, 0, :3] + [separation, 0.0, 0.0]
    return dataclasses.replace(res, x=x, truncated=True, success=success,
                               status="run time limit reached; truncated plan")


def test_a_cut_short_plan_flies_only_when_it_passes_the_plan_check():
    kwargs = dict(late=False, error=None, previous=result(0.5), x0=X0, limits=LIM, dt=DT,
                  r_drone=0.3, margin=0.2, tracking=(0.0, 0.0))
    ok = decide(_cut_short(1.0), **kwargs)
    assert ok.source == "solve" and not ok.failed
    bad = decide(_cut_short(0.55), **kwargs)
    assert bad.source != "solve" and bad.failed
    assert "drones 0 and 1 within 0.55 m at step 3" in bad.why
    # Without r_drone nothing is checked (the caller's choice; decide_for always checks).
    assert decide(_cut_short(0.55), **{**kwargs, "r_drone": None}).source == "solve"


def test_plan_check_names_what_is_wrong():
    import dataclasses

    from service.mpc import Cylinder

    res = result(1.0)
    assert plan_check(res, LIM, 0.3, 0.2, (), DT) == ""
    fast = np.array(res.x)
    fast[2, 0, 3] = 9.0
    assert "v_max" in plan_check(dataclasses.replace(res, x=fast), LIM, 0.3, 0.2, (), DT)
    boxed = Limits(a_max=3.0, p_min=(-1.0, -10.0, -10.0), p_max=(1.0, 10.0, 10.0))
    assert "position box" in plan_check(res, boxed, 0.3, 0.2, (), DT)
    path = np.asarray(res.x)[4, 0, :2]
    wall = Cylinder("w", (float(path[0]), float(path[1]) + 0.45), 0.1)
    assert "obstacle" in plan_check(res, LIM, 0.3, 0.2, [wall], DT)
    nan = np.array(res.x)
    nan[1, 0, 0] = np.nan
    assert plan_check(dataclasses.replace(res, x=nan), LIM, 0.3, 0.2, (), DT)


class Starved:
    """The centralized controller starved of CPU (the loop on a loaded machine): of every
    ``every`` solves all but one run out of time with no usable iterate (a failed result), and
    every ``bad``-th solve hands back its best iterate cut short by the budget with one drone
    sent at a_max toward its nearest neighbour (success, ``truncated``: only a plan check can
    tell). Failures are injected by count, never by timing."""

    def __init__(self, inner, every: int = 6, bad: int = 4):
        self.inner, self.every, self.bad = inner, every, bad
        self.calls = 0
        self.solves = 0

    def warm_up(self, *args, **kwargs):
        return self.inner.warm_up(*args, **kwargs)

    def reset(self):
        self.inner.reset()

    def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None, rotations=None):
        import dataclasses

        from service.mpc.model import double_integrator, rollout

        self.calls += 1
        cfg = self.inner.config
        x0 = np.asarray(x0, float)
        if self.calls % self.every:
            k, n = cfg.horizon, x0.shape[0]
            return MPCResult(False, "time budget reached, no usable iterate", "starved",
                             np.zeros((k, n, 3)), np.repeat(x0[None], k + 1, axis=0),
                             float("inf"), cfg.solve_budget_s, 0.0, 0, 0, 0, dt=cfg.dt)
        res = self.inner.solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm,
                               rotations=rotations)
        self.solves += 1
        if self.solves % self.bad or not res.success:
            return res
        p = x0[:, :3]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 1e9
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        u = np.array(res.u)
        u[:, i] = np.clip(3.0 * (p[j] - p[i]), -cfg.limits.a_max, cfg.limits.a_max)
        x = rollout(*double_integrator(cfg.dt), x0, u)
        return dataclasses.replace(res, u=u, x=x, truncated=True,
                                   status=f"{res.status}; run time limit reached, best iterate")


def starved_swap(decide_for=None, every: int = 6, bad: int = 4):
    """Eight drones swapping through the centre under a wind-like drift (0.5 m/s^2, the
    plant's own), flown by the starved controller; returns the run and its decisions. The
    solver itself has no time budget, so that the run does not depend on the machine."""
    from dataclasses import replace

    import service.simulation.closed_loop as closed_loop
    from service.mpc import FormationMPC
    from service.scenario import load_scenario
    from service.simulation import simulate

    base = load_scenario("swap")
    scenario = replace(base, duration_s=16.0, plant=replace(base.plant, response="drift=0.5"),
                       mpc=replace(base.mpc, time_budget_s=float("inf")))
    decisions = []
    policy = decide_for or closed_loop.decide_for

    def spy(*args, **kwargs):
        decision = policy(*args, **kwargs)
        decisions.append(decision)
        return decision

    original = closed_loop.decide_for
    closed_loop.decide_for = spy
    try:
        sim = simulate(scenario, controller=Starved(FormationMPC(scenario.mpc,
                                                                 scenario.formation),
                                                    every, bad))
    finally:
        closed_loop.decide_for = original
    return scenario, sim, decisions


@pytest.mark.parametrize("bad", [4, 10**6], ids=["cut-short-iterates", "failures-only"])
def test_a_starved_controller_keeps_every_pair_apart(bad):
    """Most solves fail and some hand back unchecked best iterates, tick after tick, while
    drones head for each other: the fleet flies shifted plans and brakes along the last good
    plan's path, every pair stays >= 2 r_drone apart (continuous time), nothing non-finite or
    outside the box is sent, and every fallback flies toward the last good plan's own points
    at one plan time (no stale plan, nothing for another solve). The fallback before this one
    (shift C steps open loop, then per-axis braking; cut-short plans flown unchecked) came to
    0.07 m here with the cut-short iterates and 0.24 m with failures only; this one to 0.78 m
    and 0.79 m (docs/service.md, "When solves fail"; a few cm vary between runs: OSQP times
    its adaptive rho)."""
    from service.mpc.fallback import BrakingPlan, path_point

    scenario, sim, decisions = starved_swap(every=6, bad=bad)
    r = scenario.mpc.avoidance_params.r_drone
    m = sim.metrics
    kinds = {k: sim.fallbacks.count(k) for k in set(sim.fallbacks)}
    assert kinds.get("none", 0) < 0.3 * len(sim.fallbacks)          # starved indeed
    assert kinds.get("braking", 0) >= 3 and kinds.get("shifted", 0) > 10
    assert any("cut-short" in d.why for d in decisions) == (bad < 100)
    assert m["drone_collisions"] == 0
    assert m["min_separation_m"] >= 2 * r, m["min_separation_m"]
    assert np.all(np.isfinite(sim.inputs))
    assert np.all(np.abs(sim.inputs) <= scenario.mpc.limits.a_max + 1e-12)
    good = None
    for d in decisions:
        if d.source == "solve":
            good = d.plan
            continue
        if d.plan is None:
            continue
        assert good is not None
        target = np.asarray(d.plan.x)[0, :, :3]
        taus = np.arange(0.0, scenario.mpc.horizon + 1e-9, 0.02)
        off = min(float(np.max(np.linalg.norm(path_point(good.x, t, good.dt)[0] - target,
                                              axis=1))) for t in taus)
        assert off < 0.01, (d.reason, off)
        assert isinstance(d.plan, BrakingPlan) or d.age <= scenario.mpc.control_horizon
