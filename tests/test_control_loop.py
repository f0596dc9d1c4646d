"""service.control.loop: the tick with a fake fleet and injected slow / failing solvers."""

import asyncio
import threading
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace

import numpy as np
import pytest

from service.control.loop import ControlDemand, ControlLoop, LoopDeps, LoopHooks, LoopSettings
from service.control.obstacles import ObstacleStore
from service.control.solver import SolverWorker
from service.mission.plan import build_hold_plan, build_takeoff_plan
from service.mpc import MPCConfig, MPCResult


@dataclass(frozen=True)
class State:
    sysid: int
    position: tuple
    velocity: tuple
    lost: bool = False
    armed: bool = True
    mode: str = "OFFBOARD"


class FakeFleet:
    def __init__(self, n: int = 2) -> None:
        self.states = {i + 1: State(i + 1, (0.0, 5.0 * i, -5.0), (0.5, 0.0, 0.0))
                       for i in range(n)}
        self.sent: list[tuple[int, tuple]] = []
        self.holds: list[tuple[int, tuple]] = []

    def snapshot(self):
        return dict(self.states)

    def send_acceleration(self, sysid, accel):
        self.sent.append((sysid, tuple(accel)))

    def send_position_hold(self, sysid, pos):
        self.holds.append((sysid, tuple(pos)))


class ScriptedSolver:
    """Plans a constant input; ``behaviour`` per call: ok | slow | fail | raise | nan."""

    def __init__(self, config, formation, script, release):
        self.k = config.horizon
        self.n = formation.offsets.shape[0]
        self.script = script
        self.release = release

    def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None):
        what = self.script.pop(0) if self.script else "ok"
        if what == "slow":
            self.release.wait(2.0)
        if what == "raise":
            raise RuntimeError("solver blew up")
        u = np.full((self.k, self.n, 3), 0.25)
        u[:, :, 1] = np.arange(self.k)[:, None] * 0.1    # step index visible in the y input
        if what == "nan":
            u[0, 0, 0] = np.nan
        x = np.zeros((self.k + 1, self.n, 6))
        x[0] = x0
        return MPCResult(what != "fail", what, "scripted", u, x, 0.0, 0.001, 0.0, 1, 0, 0, dt=0.1)

    def reset(self):
        pass


def make_loop(script, n=2, time_scale=1.0, clock=time.monotonic, solver=None):
    """A loop on a FakeFleet; ``solver`` (a ScriptedSolver subclass) replaces ScriptedSolver,
    ``clock`` the loop's clock (the service time starts at its reading here)."""
    fleet = FakeFleet(n)
    release = threading.Event()
    make = solver or ScriptedSolver
    worker = SolverWorker(lambda c, f: make(c, f, script, release))
    positions = np.array([s.position for s in fleet.states.values()])
    plan = build_hold_plan(build_takeoff_plan(tuple(fleet.states), positions, 5.0, 1.0),
                           np.array([0.0, 2.5, -5.0]))
    demand = ControlDemand(plan=plan, t_ref=0.0, send=frozenset(fleet.states))
    events = []
    loop = ControlLoop(
        LoopDeps(fleet=fleet, demand=lambda t, s: demand, obstacles=ObstacleStore(),
                 mpc_config=lambda: MPCConfig(horizon=6, control_horizon=3), worker=worker,
                 clock=clock),
        LoopSettings(tick_hz=10.0, time_scale=time_scale, deadline_fraction=0.3),
        LoopHooks(on_event=lambda kind, msg, level, v: events.append((kind, msg))))
    return loop, fleet, worker, release, events


def last_inputs(fleet, n=2):
    return np.array([a for _, a in fleet.sent[-n:]])


async def test_fresh_solves_are_sent():
    loop, fleet, worker, release, events = make_loop(["ok", "ok"])
    try:
        report = await loop.step()
        assert report.source == "solve"
        np.testing.assert_allclose(last_inputs(fleet)[:, 0], [0.25, 0.25])
        assert set(report.plans) == {1, 2}
        assert not events
    finally:
        release.set()
        worker.close()


async def test_overrun_uses_shifted_plan_and_is_counted(monkeypatch):
    # The plan's own inputs, step by step: no feedback toward its (scripted, inconsistent)
    # states.
    monkeypatch.setattr("service.control.decision.TRACKING", (0.0, 0.0))
    loop, fleet, worker, release, events = make_loop(["ok", "slow", "ok"])
    try:
        await loop.step()
        report = await loop.step()          # the slow solve misses its 30 ms deadline
        assert report.source == "shifted"
        np.testing.assert_allclose(last_inputs(fleet)[:, 1], [0.1, 0.1])   # step 1 of plan 0
        assert loop.metrics.late_solves == 1 and loop.metrics.shifted == 1
        assert any(kind == "fallback" for kind, _ in events)
        report = await loop.step()          # the thread is still busy: shifted again
        assert report.source == "shifted"
        np.testing.assert_allclose(last_inputs(fleet)[:, 1], [0.2, 0.2])
    finally:
        release.set()
        worker.close()


async def test_failures_brake_and_never_send_nan():
    # No good plan yet: every failure brakes.
    loop, fleet, worker, release, events = make_loop(["fail", "raise", "nan", "ok"])
    try:
        for expected in ("brake", "brake", "brake", "solve"):
            report = await loop.step()
            assert report.source == expected
            assert np.all(np.isfinite(last_inputs(fleet)))
        assert loop.metrics.solver_failures == 3 and loop.metrics.brake == 3
        braking = -np.array([0.5, 0.0, 0.0]) / 0.1
        assert np.allclose(fleet.sent[0][1], np.clip(braking, -4, 4))
        assert any(kind == "solver_failure" for kind, _ in events)
    finally:
        release.set()
        worker.close()


async def test_lost_vehicle_is_left_out_of_the_solve():
    loop, fleet, worker, release, _ = make_loop(["ok", "ok"], n=3)
    try:
        await loop.step()
        fleet.states[2] = State(2, (0.0, 5.0, -5.0), (0.0, 0.0, 0.0), lost=True)
        fleet.sent.clear()
        report = await loop.step()
        assert report.sysids == (1, 3)
        assert {s for s, _ in fleet.sent} == {1, 3}
    finally:
        release.set()
        worker.close()


async def test_schedule_is_drift_free_and_counts_skips():
    clock = {"t": 0.0}
    starts = []

    async def fake_sleep(delay):
        clock["t"] += delay
        await asyncio.sleep(0)

    loop, _, worker, release, _ = make_loop([], clock=lambda: clock["t"])
    loop.sleep = fake_sleep

    enough = asyncio.Event()

    async def fake_step():
        starts.append(clock["t"])
        clock["t"] += 0.01 if len(starts) != 3 else 0.35    # tick 3 overruns by 3.5 periods
        if len(starts) >= 8:
            enough.set()
        await asyncio.sleep(0)

    loop.step = fake_step
    task = asyncio.ensure_future(loop.run())
    try:
        await asyncio.wait_for(enough.wait(), 5.0)
    finally:
        task.cancel()
        release.set()
        worker.close()
    with pytest.raises(asyncio.CancelledError):
        await task
    # Tick 2 ends at 0.55 s: slots 3 and 4 are skipped (counted), slot 5 runs at once (late by
    # 50 ms, recorded as jitter), and later ticks are back on the k * period grid (no drift).
    np.testing.assert_allclose(starts[:8], [0.0, 0.1, 0.2, 0.55, 0.6, 0.7, 0.8, 0.9], atol=1e-9)
    assert loop.metrics.skipped_ticks == 2
    assert loop.metrics.jitter_ms.summary()["max"] == pytest.approx(50.0)


async def test_failure_after_a_good_plan_flies_it_shifted(monkeypatch):
    # The plan's own inputs, step by step: no feedback toward its (scripted, inconsistent)
    # states.
    monkeypatch.setattr("service.control.decision.TRACKING", (0.0, 0.0))
    loop, fleet, worker, release, _ = make_loop(["ok", "fail", "raise"])
    try:
        await loop.step()
        for step in (1, 2):
            report = await loop.step()
            assert report.source == "shifted"
            np.testing.assert_allclose(last_inputs(fleet)[:, 1], [0.1 * step] * 2)
        assert loop.metrics.solver_failures == 2 and loop.metrics.shifted == 2
    finally:
        release.set()
        worker.close()


async def test_solver_sees_velocities_inside_the_speed_box():
    """A vehicle that overshot v_max (acceleration lag) is planned from the box edge, so the
    QP stays feasible; what goes out is still that solve's input, not a brake."""
    seen: list[np.ndarray] = []

    class Recording(ScriptedSolver):
        def solve(self, x0, *args, **kwargs):
            seen.append(np.array(x0))
            return super().solve(x0, *args, **kwargs)

    loop, fleet, worker, release, _events = make_loop(["ok"], solver=Recording)
    v_max = MPCConfig().limits.v_max
    fleet.states[1] = State(1, (0.0, 0.0, -5.0), (v_max + 0.4, -(v_max + 1.0), 0.1))
    try:
        report = await loop.step()
        assert report.source == "solve"
        vel = seen[-1][:, 3:]
        assert np.all(np.abs(vel) < v_max)
        assert vel[0, 0] == pytest.approx(v_max * (1 - 0.002))
        assert vel[0, 1] == pytest.approx(-v_max * (1 - 0.002))
        assert vel[0, 2] == pytest.approx(0.1)            # inside the box: untouched
        np.testing.assert_allclose(last_inputs(fleet)[:, 0], [0.25, 0.25])
    finally:
        release.set()
        worker.close()


async def test_vehicle_inside_an_obstacle_is_planned_against_its_cut_back_part():
    """The obstacle is never left out when a drone is in it: the solve gets the part behind
    the drone, and the cut is reported as a fallback event."""
    got: list[tuple] = []

    class Recording(ScriptedSolver):
        def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None):
            got.append(tuple(obstacles))
            return super().solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm)

    loop, fleet, worker, release, events = make_loop(["ok"], solver=Recording)
    from service.control.obstacles import ObstacleRecord
    from service.mpc import clearance
    loop.obstacles.add(ObstacleRecord("box", "prism", vertices=((-0.5, -1.0), (3.0, -1.0),
                                                                 (3.0, 1.0), (-0.5, 1.0))), 0.0)
    try:
        await loop.step()
        (cut,) = got[-1]
        p = np.array([fleet.states[1].position])
        cfg = MPCConfig().avoidance_params
        assert clearance(cut, p)[0] >= cfg.r_drone + cfg.margin
        assert min(x for x, _ in cut.vertices) > 0.0      # the part east of the drone remains
        assert any(k == "fallback" and "box cut back" in m for k, m in events), events
    finally:
        release.set()
        worker.close()


async def test_each_vehicles_uncertainty_reaches_the_solve_as_its_pair_growth():
    """The separation of a pair grows by both vehicles' position uncertainty: the fix ages'
    (none here) plus what the mission says (a vehicle re-joining)."""
    got: list[np.ndarray | None] = []

    class Recording(ScriptedSolver):
        def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None, pair_grow=None):
            got.append(pair_grow)
            return super().solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm)

    loop, _fleet, worker, release, _ = make_loop(["ok", "ok"], solver=Recording)
    plain = loop.demand
    extra = {2: 0.25}
    loop.demand = lambda t, s: replace(plain(t, s), uncertainty=dict(extra))
    try:
        report = await loop.step()
        assert report.source == "solve"
        np.testing.assert_allclose(got[-1], [0.0, 0.25])
        extra[1] = 0.1                                # another tick, another growth ...
        assert (await loop.step()).source == "solve"
        np.testing.assert_allclose(got[-1], [0.1, 0.25])
        assert worker.rebuilds == 1                   # ... the same built solver
    finally:
        release.set()
        worker.close()


@dataclass(frozen=True)
class TimedState(State):
    last_position_time: float = 0.0


@pytest.mark.parametrize(("time_scale", "stale"), [(1.0, False), (2.0, True)])
async def test_silent_vehicle_is_flown_around_after_half_a_second_of_vehicle_time(
        time_scale, stale):
    """0.3 s (wall) without a position: fresh at real time, but 0.6 s of vehicle time at
    --time-scale 2, so that vehicle leaves the solve and becomes a lost-vehicle obstacle
    before the bridge declares its link lost."""

    loop, fleet, worker, release, _ = make_loop(["ok", "ok"], n=3, time_scale=time_scale)
    now = time.monotonic()
    for s, st in list(fleet.states.items()):
        age = 0.3 if s == 2 else 0.0
        fleet.states[s] = TimedState(s, st.position, st.velocity, last_position_time=now - age)
    try:
        report = await loop.step()
        assert report.sysids == ((1, 3) if stale else (1, 2, 3))
        assert ("lost-2" in {o.id for o in report.obstacles}) is stale
    finally:
        release.set()
        worker.close()


@dataclass(frozen=True)
class DelayedState(State):
    fix_age_s: float = 0.3            # the fix was sampled 0.3 s before the snapshot
    uplink_latency_s: float = 0.2


async def test_states_are_predicted_over_the_link_delay_before_the_solve():
    now = [0.0]
    loop, fleet, worker, release, _ = make_loop(["ok", "ok", "ok"], clock=lambda: now[0])
    loop.start_state.state_estimation = lambda: False  # the fixes as given (tested elsewhere)
    fleet.states = {s: DelayedState(s, st.position, st.velocity)
                    for s, st in fleet.states.items()}
    try:
        # No command sent yet: the fix coasts from its sample time (-0.3 s) to when this tick's
        # setpoint acts (+0.2 s); the scripted solver's plan starts at the state it was given.
        report = await loop.step()
        assert loop.lead_s == pytest.approx(0.2)
        assert report.plans[1][0][0] == pytest.approx(0.5 * 0.5, abs=1e-3)
        # Next tick: tick 0's input (0.25 m/s² north and down) acts from 0.2 s, for 0.1 s.
        now[0] = 0.1
        report = await loop.step()
        assert report.plans[1][0][0] == pytest.approx(0.25 + 0.5 * 0.25 * 0.1**2, abs=1e-3)
        assert report.plans[2][0][2] == pytest.approx(-5.0 + 0.5 * 0.25 * 0.1**2, abs=1e-3)
        loop.start_state.delay_compensation = lambda: False
        now[0] = 0.2
        report = await loop.step()
        assert loop.lead_s == 0.0 and report.plans[1][0][0] == pytest.approx(0.0, abs=1e-3)
    finally:
        release.set()
        worker.close()


# ---- supervision: no exception ends the loop ------------------------------------------------

def bad_obstacle(store: ObstacleStore) -> None:
    """What POST /api/obstacles stored before validation: a speed that overflows to inf (a
    scenario's obstacles are stored as given: the way past validation, on purpose)."""
    from service.mpc import Cylinder

    store.load_scenario((Cylinder(id="obs-bad", center=(700.0, 700.0), radius=1.0,
                                  velocity=(1e308, 0.0)),), t0=0.0)


async def test_a_faulty_obstacle_fails_the_tick_which_flies_a_position_hold():
    later = [0.0]
    loop, fleet, worker, release, events = make_loop(
        ["ok"] * 10, clock=lambda: time.monotonic() + later[0])
    try:
        assert await loop.tick() is not None
        sent_before = len(fleet.sent)
        bad_obstacle(loop.obstacles)
        later[0] = 5.0                       # 5 s on: the obstacle's centre is at inf now
        for _ in range(3):
            assert await loop.tick() is None
        assert loop.metrics.loop_errors == 3
        assert "obs-bad" in loop.metrics.last_error or "inf" in loop.metrics.last_error
        assert loop.metrics.ticks == 4       # failed ticks are ticks: metrics are not frozen
        assert len(fleet.sent) == sent_before          # no acceleration from a failed tick
        held = fleet.holds[-6:]
        assert {s for s, _ in held} == {1, 2}
        assert all(np.all(np.isfinite(p)) for _, p in held)
        # Latched: held where they were when the trouble began, not chased tick by tick.
        assert held[0][1] == held[2][1] == fleet.states[1].position
        assert sum(kind == "loop_error" for kind, _ in events) == 3
        loop.obstacles.delete("obs-bad")
        assert await loop.tick() is not None            # back to flying the controller
        assert len(fleet.sent) == sent_before + 2
        assert loop.recent_errors() == 3
    finally:
        release.set()
        worker.close()


async def test_run_survives_a_fleet_that_raises():
    class FlakyFleet(FakeFleet):
        calls = 0

        def snapshot(self):
            FlakyFleet.calls += 1
            if FlakyFleet.calls % 2 == 0:
                raise ConnectionError("bridge snapshot failed")
            return super().snapshot()

    loop, _, worker, release, _events = make_loop(["ok"] * 50)
    loop.fly(FlakyFleet(2), shadow=False)
    task = asyncio.ensure_future(loop.run())
    try:
        for _ in range(200):
            if loop.metrics.loop_errors >= 3 and loop.last_good_tick_wall is not None:
                break
            await asyncio.sleep(0.02)
        assert not task.done()
        assert loop.running
        assert loop.metrics.loop_errors >= 3
        assert "ConnectionError: bridge snapshot failed" in loop.metrics.last_error
    finally:
        task.cancel()
        release.set()
        worker.close()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert not loop.running


async def test_a_non_finite_acceleration_is_never_sent(monkeypatch):
    import service.control.loop as loop_module

    real = loop_module.decide_for

    def poisoned(*args, **kwargs):
        d = real(*args, **kwargs)
        inputs = np.array(d.inputs, float)
        inputs[1, 2] = np.inf
        from dataclasses import replace as dc_replace
        return dc_replace(d, inputs=inputs)

    loop, fleet, worker, release, _events = make_loop(["ok"])
    monkeypatch.setattr(loop_module, "decide_for", poisoned)
    try:
        assert await loop.tick() is None
        assert fleet.sent == []              # not even the vehicle whose input was finite
        assert "non-finite acceleration" in loop.metrics.last_error
        assert {s for s, _ in fleet.holds} == {1, 2}
    finally:
        release.set()
        worker.close()


async def test_a_broken_event_sink_does_not_stop_the_fallback():
    later = [0.0]
    loop, fleet, worker, release, _ = make_loop(["ok"], clock=lambda: time.monotonic() + later[0])

    def sink(*a):
        raise RuntimeError("sink down")

    loop.on_event = sink
    bad_obstacle(loop.obstacles)
    later[0] = 5.0
    try:
        assert await loop.tick() is None
        assert {s for s, _ in fleet.holds} == {1, 2}
    finally:
        release.set()
        worker.close()


async def test_far_obstacles_are_neither_examined_nor_reported_by_the_tick():
    from service.control.obstacles import ObstacleRecord

    loop, _, worker, release, _events = make_loop(["ok"] * 3)
    store = loop.obstacles
    for i in range(3000):
        a = 2 * np.pi * i / 3000
        store.add(ObstacleRecord("", "cylinder", center=(1000 * np.cos(a), 1000 * np.sin(a)),
                                 radius=2.0, velocity=(0.5, 0.0)), 0.0)
    store.add(ObstacleRecord("near", "cylinder", center=(6.0, 2.5), radius=0.5), 0.0)
    store.rebuild(0.0)
    try:
        report = await loop.tick()
        assert [o.id for o in report.obstacles] == ["near"]     # what the frame carries
        assert store.last_examined <= 5
    finally:
        release.set()
        worker.close()


def test_prediction_uses_the_vehicle_models_own_dead_time():
    from service.control.identification import AxisModel, VehicleModel, VehicleModels
    from service.control.start import identified_response

    loop, _, worker, release, _ = make_loop(["ok"])
    try:
        still = State(1, (0, 0, 0), (0, 0, 0))
        assert identified_response(loop.models, 1, still).dead_time_s == 0
        models = VehicleModels(0.1)
        loop.start_state.models = models
        st = SimpleNamespace(autopilot="px4", latency_s=0.05)
        # Not identified yet: PX4's measured default (0.1 s), as a pure vehicle delay; while
        # the online check has not confirmed it the mapping inverts nothing, so the prediction
        # integrates its drag; once confirmed (inverted) it is a delayed double integrator.
        m = identified_response(loop.models, 1, st)
        assert (m.gain, m.drag, m.dead_time_s) == (1.0, 1.0, pytest.approx(0.1))
        models.seed(1, "px4", status=["confirmed"] * 3)
        m = identified_response(loop.models, 1, st)
        assert (m.gain, m.drag, m.dead_time_s) == (1.0, 0.0, pytest.approx(0.1))
        # Identified (fitted on the fixes' sample times: the autopilot's own), taken as it is;
        # the link's delays are the prediction's to add, and a dead time past the trusted
        # bound is cut to it.
        ax = AxisModel(1.1, 0.9, 0.2, 0.07, None, identified=True)
        models.seed(1, "px4", model=VehicleModel("px4", (ax, ax, ax)))
        assert identified_response(loop.models, 1, st).dead_time_s == pytest.approx(0.2)
        ax = AxisModel(1.1, 0.9, 0.45, 0.07, None, identified=True)
        models.seed(1, "px4", model=VehicleModel("px4", (ax, ax, ax)))
        assert identified_response(loop.models, 1, st).dead_time_s == pytest.approx(0.3)
        # Mapping off: the prediction integrates the vehicle's own gain and drag.
        models.enabled = False
        m = identified_response(loop.models, 1, st)
        assert (m.gain, m.drag) == (1.1, 0.9)
    finally:
        release.set()
        worker.close()


async def test_a_prepared_solver_is_not_rebuilt_by_the_first_ticks():
    loop, fleet, worker, release, _events = make_loop(["ok", "ok", "ok"])
    demand = loop.demand(0.0, fleet.snapshot())
    joining = ControlDemand(plan=demand.plan, send=demand.send, v_max=1.0)
    try:
        assert await loop.prepare([joining, demand]) is None
        assert worker.rebuilds == 2
        report = await loop.step()              # the take-off / flight settings
        assert report.source == "solve" and loop.metrics.late_solves == 0
        loop.demand = lambda t, s: joining      # the join's speed limit: built too
        assert (await loop.step()).source == "solve"
        assert worker.rebuilds == 2
    finally:
        release.set()
        worker.close()


async def test_prepare_says_when_there_is_nothing_to_build_for():
    loop, _fleet, worker, release, _events = make_loop([])
    try:
        assert await loop.prepare([ControlDemand()]) is not None
        assert worker.rebuilds == 0
    finally:
        release.set()
        worker.close()


@dataclass(frozen=True)
class AutopilotState(State):
    autopilot: str = "px4"


@pytest.mark.parametrize(("autopilot", "estimated"), [("px4", True), ("ardupilot", False)])
async def test_px4_velocities_are_estimated_from_the_fixes(autopilot, estimated):
    """Fixes that move 0.5 m/s while the autopilot reports 0.8 m/s: PX4's velocity is taken
    from how the fixes move; ArduPilot's as reported."""
    now = [0.0]
    loop, fleet, worker, release, _ = make_loop(["ok"] * 12, clock=lambda: now[0])
    loop.start_state.delay_compensation = lambda: False
    seen = []
    solve = worker.solve

    async def spy(req, deadline_s):
        seen.append(np.array(req.x0))
        return await solve(req, deadline_s)

    worker.solve = spy
    try:
        for k in range(12):
            now[0] = 0.1 * k
            fleet.states = {s: AutopilotState(s, (0.05 * k, 5.0 * (s - 1), -5.0), (0.8, 0.0, 0.0),
                                              autopilot=autopilot) for s in (1, 2)}
            await loop.step()
        v_north = seen[-1][:, 3]
        if estimated:
            assert np.all(v_north < 0.7), v_north
        else:
            np.testing.assert_allclose(v_north, 0.8)
    finally:
        release.set()
        worker.close()


async def test_fly_switches_the_fleet_and_shadow_mode_and_forgets_the_old_plan():
    loop, fleet, worker, release, _ = make_loop(["ok", "ok", "ok"])
    try:
        await loop.step()
        assert loop.memory.plan is not None and len(fleet.sent) == 2
        replayed = FakeFleet(2)
        loop.fly(replayed, shadow=True)
        assert loop.memory.plan is None and loop.controlled() == {}
        report = await loop.step()
        assert report.source == "solve" and replayed.sent == [] and len(fleet.sent) == 2
        loop.fly(fleet, shadow=False)
        await loop.step()
        assert len(fleet.sent) == 4 and replayed.sent == []
    finally:
        release.set()
        worker.close()
