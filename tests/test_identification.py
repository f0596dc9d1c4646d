"""service.control.identification: the response model recovered from commands and velocities."""

import asyncio
import math
import random
import time

import numpy as np
import pytest

from service.control.identification import (
    DEFAULTS,
    DRAG_TERM_MAX,
    AxisModel,
    ResponseIdentifier,
    VehicleModel,
    VehicleModels,
    accept,
    fit_axis,
)
from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port
from sim_sitl_stub.dynamics import DynamicsParams, PointMass
from sim_sitl_stub.response import parse_response
from sim_sitl_stub.testing import GcsLink

DT = 0.1
KNOWN = "gain=1.1,drag=0.8,dead_time=0.12,tau=0.05,jerk=6"
TRUTH = {"gain": 1.1, "drag_per_s": 0.8, "dead_time_s": 0.12, "tau_s": 0.05, "jerk_max": 6.0}


def excitation(rng: random.Random, v: list[float]) -> tuple[float, float, float]:
    """Random steps held 0.5 s, with a little velocity feedback so the vehicle stays near."""
    return tuple(rng.uniform(-1.5, 1.5) - 0.5 * v[i] for i in range(3))  # type: ignore[return-value]


def flown(spec: str, ticks: int = 130, jitter: float = 0.0, seed: int = 4, noise: float = 0.0):
    """(t, u, v) of a stub point mass flying ``spec``, sampled like the control loop does."""
    pm = PointMass(DynamicsParams(), position=(0.0, 0.0, -50.0), response=parse_response(spec))
    rng = random.Random(seed)
    ts, us, vs = [], [], []
    t, u = 0.0, (0.0, 0.0, 0.0)
    for k in range(ticks):
        ts.append(t)
        vs.append(tuple(x + rng.gauss(0.0, noise) for x in pm.v))
        if k % 5 == 0:
            u = excitation(rng, pm.v)
        us.append(u)
        steps = 20 + (rng.randint(-round(20 * jitter), round(20 * jitter)) if jitter else 0)
        for _ in range(steps):
            pm.step((0.0, 0.0, 0.0), u)
        t += steps * pm.dt
    return np.array(ts), np.array(us), np.array(vs)


def assert_close(axis: object, truth: dict[str, float], rel: float = 0.1) -> None:
    for key, value in truth.items():
        assert getattr(axis, key) == pytest.approx(value, rel=rel), key


def test_known_vehicle_is_recovered_within_10_percent_on_every_axis() -> None:
    ident = ResponseIdentifier("px4", DT)
    t, u, v = flown(KNOWN)
    for k in range(len(t)):
        ident.observe(float(t[k]), v[k], u[k])
    model = ident.fit()
    assert model.identified
    for axis in model.axes:
        assert axis.identified and axis.r2 is not None and axis.r2 > 0.99
        assert_close(axis, TRUTH)


def test_jittered_ticks_and_noisy_velocities_still_recover_gain_and_drag() -> None:
    # Ticks 80-120 ms apart, like a loaded machine; a correlated-noise-free 3 cm/s error.
    t, u, v = flown(KNOWN, ticks=130, jitter=0.2, noise=0.03)
    fit = fit_axis(u[:-1, 0], v[:, 0], DT, t)
    assert accept(fit) and fit is not None
    assert fit.gain == pytest.approx(1.1, rel=0.1)
    assert fit.drag_per_s == pytest.approx(0.8, rel=0.1)
    assert fit.dead_time_s == pytest.approx(0.12, abs=0.03)


def flown_over_a_link(spec: str, ticks: int = 130, uplink_steps: int = 6, loss: float = 0.3,
                      seed: int = 5):
    """(t, u, v, age) as the loop sees a stub point mass through a link: telemetry at 20 Hz
    (every 10 physics steps, out of phase with the ticks), a ``loss`` fraction of it lost (a
    tick then sees an older fix again) and each command arriving ``uplink_steps`` after it went
    out."""
    pm = PointMass(DynamicsParams(), position=(0.0, 0.0, -50.0), response=parse_response(spec))
    rng = random.Random(seed)
    ts, us, vs, ages = [], [], [], []
    fix_v, fix_t = tuple(pm.v), 0.0
    acting = pending = (0.0, 0.0, 0.0)
    n = 0
    for k in range(ticks):
        t = n * pm.dt
        ts.append(t)
        vs.append(fix_v)
        ages.append(t - fix_t)
        if k % 5 == 0:
            pending = excitation(rng, list(fix_v))
        us.append(pending)
        for step in range(20):
            if step == uplink_steps:
                acting = pending
            pm.step((0.0, 0.0, 0.0), acting)
            n += 1
            if n % 10 == 3 and rng.random() >= loss:
                fix_v, fix_t = tuple(pm.v), n * pm.dt
    return np.array(ts), np.array(us), np.array(vs), np.array(ages)


def test_fixes_at_their_sample_times_give_the_autopilots_own_dead_time() -> None:
    # The ticks see fixes 0-0.2 s old (20 Hz, 30 % lost: some seen twice) and the commands
    # arrive 30 ms after they went out. Placed at their sample times, the fit gets the
    # vehicle's own 0.12 s and its drag; at the tick times the dead time holds the link's delays.
    t, u, v, age = flown_over_a_link(KNOWN)
    uplink = 6 * 0.005
    ident = ResponseIdentifier("px4", DT)
    on_ticks = ResponseIdentifier("px4", DT)
    for k in range(len(t)):
        ident.observe(float(t[k]), v[k], u[k], age=float(age[k]), uplink_s=uplink)
        on_ticks.observe(float(t[k]), v[k], u[k])
    _, _, _, _, sampled = ident.fit_job()
    assert sampled is not None and np.allclose(sampled, t[-sampled.size:] - age[-sampled.size:]
                                               - uplink)
    for axis in ident.fit().axes[:2]:
        assert axis.identified
        assert axis.gain == pytest.approx(1.1, rel=0.05)
        assert axis.drag_per_s == pytest.approx(0.8, rel=0.05)
        assert axis.dead_time_s == pytest.approx(0.12, abs=0.015)
    for axis in on_ticks.fit().axes[:2]:
        assert not axis.identified or axis.dead_time_s > 0.12 + uplink


def test_a_window_without_every_fix_age_is_fitted_on_tick_times() -> None:
    ident = ResponseIdentifier("px4", DT)
    t, u, v = flown(KNOWN)
    for k in range(len(t)):
        ident.observe(float(t[k]), v[k], u[k], age=None if k == 70 else 0.0)
    assert ident.fit_job()[4] is None
    assert ident.fit().identified


def test_px4_and_ardupilot_presets_identify_as_their_table() -> None:
    t, u, v = flown("preset=px4,noise=0,drift=0")
    px4 = fit_axis(u[:-1, 0], v[:, 0], DT, t)
    assert accept(px4) and px4 is not None
    assert px4.gain == pytest.approx(1.0, rel=0.1) and px4.drag_per_s == pytest.approx(1.0, 0.1)
    assert px4.dead_time_s == pytest.approx(0.1, abs=0.02) and px4.jerk_max == math.inf
    t, u, v = flown("ardupilot")
    ardu = fit_axis(u[:-1, 0], v[:, 0], DT, t)
    assert accept(ardu) and ardu is not None
    assert abs(ardu.drag_per_s) < 0.05 and ardu.jerk_max == pytest.approx(5.6, rel=0.15)


def test_without_excitation_the_defaults_stay_and_say_not_identified() -> None:
    ident = ResponseIdentifier("ardupilot", DT)
    for k in range(130):
        ident.observe(k * DT, (1.0, 0.0, 0.0), (0.3, 0.0, 0.0))  # constant command
    model = ident.fit()
    assert not model.identified
    assert model.axes == DEFAULTS["ardupilot"]
    assert fit_axis(np.full(100, 0.3), np.linspace(0, 3, 101), DT) is None


def test_a_hole_in_the_command_history_restarts_the_window() -> None:
    ident = ResponseIdentifier("px4", DT)
    t, u, v = flown(KNOWN)
    for k in range(len(t)):
        if k == 70:
            ident.observe(float(t[k]), v[k], None)   # a tick without a setpoint
        else:
            ident.observe(float(t[k]), v[k], u[k])
    assert not ident.due                              # 59 samples since the hole: not enough
    assert not ident.fit().identified


def test_vehicle_models_invert_gain_and_drag_and_plan_ardupilot_jerk() -> None:
    models = VehicleModels(DT)
    # PX4's default (D 1 /s) is unchecked: none of it is inverted until confirmed.
    a = models.command(1, (0.5, 0.0, -0.2), (1.5, 0.0, 0.0), "px4")
    assert a == pytest.approx((0.5, 0.0, -0.2))
    models.seed(1, "px4", status=["confirmed"] * 3)
    a = models.command(1, (0.5, 0.0, -0.2), (1.5, 0.0, 0.0), "px4")
    assert a == pytest.approx(((0.5 + 1.0 * 1.5) / 1.0, 0.0, -0.2))
    a = models.command(2, (1.05, 0.0, 0.0), (1.0, 0.0, 0.0), "ardupilot")
    assert a == pytest.approx((1.0, 0.0, 0.0))           # K 1.05, no drag: nothing to check
    # Bounded by a_max (the loop's limit): the drag term to 2/3 of it so that full planned
    # braking stays braking whatever the model says, the setpoint's norm to a_max plus that.
    assert math.hypot(*models.command(1, (3.0, 3.0, 0.0), (2.0, 2.0, 0.0), "px4", 4.0)) == (
        pytest.approx(4.0 * 5.0 / 3.0))
    brake = models.command(1, (-3.0, 0.0, 0.0), (5.0, 0.0, 0.0), "px4", 3.0)
    assert brake[0] == pytest.approx(-1.0)
    models.seed(1, "px4", status=["rejected"] * 3)
    assert models.command(1, (0.5, 0.0, -0.2), (1.5, 0.0, 0.0), "px4") == (
        pytest.approx((0.5, 0.0, -0.2)))
    assert models.planning_jerk({1: "px4", 2: "ardupilot"}) == 5.0
    assert models.planning_jerk({1: "px4"}) is None
    off = VehicleModels(DT, enabled=False)
    assert off.command(1, (0.5, 0.0, 0.0), (1.5, 0.0, 0.0), "px4") == (0.5, 0.0, 0.0)
    body = models.to_json(1, "px4")
    assert body["identified"] is False and body["axes"]["north"]["dead_time_s"] == 0.1
    assert set(body["axes"]) == {"north", "east", "down"}


class _State:
    def __init__(self, v: tuple[float, float, float], autopilot: str = "px4") -> None:
        self.velocity, self.autopilot = v, autopilot


def test_a_seeded_vehicle_model_and_verdict_are_flown_and_stand_until_evidence() -> None:
    """``seed``: a model known from an earlier flight and its check verdicts are used at once
    (an identified axis is not reset to the default by the next observe); a seed that does not
    fit says which vehicle and what is wrong."""
    models = VehicleModels(DT, background=False)
    ax = AxisModel(1.2, 0.5, 0.1, 0.05, None, identified=True)
    models.seed(3, "px4", model=VehicleModel("px4", (ax, ax, ax)), status=["confirmed"] * 3)
    assert models.check_status(3) == ("confirmed",) * 3
    models.observe(0.0, {3: _State((1.0, 0.0, 0.0))}, {})
    assert models.model(3, "px4").axes[0].gain == 1.2
    assert models.command(3, (0.6, 0.0, 0.0), (1.0, 0.0, 0.0), "px4")[0] == (
        pytest.approx((0.6 + 0.5 * 1.0) / 1.2))
    models.seed(3, "px4", status=("rejected", "checking", "confirmed"))
    assert models.check_status(3) == ("rejected", "checking", "confirmed")
    assert models.model(3, "px4").axes[0].gain == 1.2              # the model stays
    with pytest.raises(ValueError, match=r"vehicle 3: model for autopilot 'px4', seeded as "
                                         r"'ardupilot'"):
        models.seed(3, "ardupilot", model=VehicleModel("px4", (ax, ax, ax)))
    with pytest.raises(ValueError, match=r"vehicle 4: status .* got \['confirmed'\]"):
        models.seed(4, "px4", status=["confirmed"])
    with pytest.raises(ValueError, match=r"vehicle 4: status .* got \['ok', 'ok', 'ok'\]"):
        models.seed(4, "px4", status=["ok"] * 3)
    assert models.check_status(4) == ("checking",) * 3               # nothing half-seeded


def test_vehicle_models_observe_fits_one_axis_per_tick_and_identifies() -> None:
    models = VehicleModels(DT, background=False)
    t, u, v = flown(KNOWN)
    for k in range(len(t)):
        models.observe(float(t[k]), {7: _State(tuple(v[k]))}, {7: tuple(u[k])})
    model = models.model(7)
    assert model.identified
    assert_close(model.axes[0], TRUTH)


async def test_the_fits_run_in_the_identifiers_own_thread_and_land_between_ticks() -> None:
    import threading

    models = VehicleModels(DT)          # background: the service's way
    t, u, v = flown(KNOWN)
    seen: set[str] = set()
    real_fit = fit_axis

    def spy(*args):
        seen.add(threading.current_thread().name)
        return real_fit(*args)

    import service.control.identification as ident_module
    ident_module.fit_axis, saved = spy, ident_module.fit_axis
    try:
        for k in range(len(t)):
            models.observe(float(t[k]), {7: _State(tuple(v[k]))}, {7: tuple(u[k])})
        deadline = time.monotonic() + 60.0     # generous: a loaded machine
        while not (models.model(7).identified and not models.fitting):
            assert time.monotonic() < deadline, models.fits_applied
            await asyncio.sleep(0.02)           # the fits finish in their thread meanwhile
            models.observe(float(t[-1]) + 0.1, {}, {})
    finally:
        ident_module.fit_axis = saved
        models.close()
    assert seen and all(name.startswith("vehicle-model-fit") for name in seen), seen
    assert models.fits_applied >= 2 and models.model(7).identified
    assert_close(models.model(7).axes[0], TRUTH)
    models.close()                      # idempotent; a later observe would start a new thread


@pytest.mark.e2e
async def test_identification_through_a_stub_vehicle_over_mavlink() -> None:
    """A stub configured with known parameters, flown by acceleration setpoints over UDP; the
    velocities come back in LOCAL_POSITION_NED (what the service sees)."""
    port = free_udp_base_port(1)
    gcs = GcsLink(port)
    config = StubConfig(ready_after_s=0.0, time_scale=2.0, response=parse_response(KNOWN))
    rng = random.Random(9)
    ident = ResponseIdentifier("px4", DT)
    try:
        async with StubFleet(1, config, base_port=port) as fleet:
            await gcs.recv("HEARTBEAT")
            assert (await gcs.command(1, 400, 1)).result == 0
            await gcs.command(1, 22, 0, 0, 0, math.nan, math.nan, math.nan, config.home[2] + 15)
            await fleet.wait_until(lambda: fleet.vehicles[0].state.mode == "AUTO.LOITER", 40.0)
            for _ in range(12):
                gcs.send_accel(1, (0.0, 0.0, 0.0))
                await fleet.sleep(DT)
            assert (await gcs.command(1, 176, 1, 6)).result == 0        # OFFBOARD
            velocity = sampled_at = None
            u = (0.0, 0.0, 0.0)
            boot = fleet.vehicles[0].start_time     # the stub's boot clock, on the fleet's time
            for k in range(140):
                for msg in gcs.poll():
                    if msg.get_type() == "LOCAL_POSITION_NED":
                        velocity = (msg.vx, msg.vy, msg.vz)
                        sampled_at = boot + msg.time_boot_ms / 1000.0
                if k % 5 == 0 and velocity is not None:
                    u = excitation(rng, list(velocity))
                    u = (u[0], u[1], 0.3 * u[2])                        # stay airborne
                gcs.send_accel(1, u)
                # Each fix with its age, as the bridge gives it (fix_age_s): LOCAL_POSITION_NED
                # at 20 Hz read at 10 Hz ticks is 0-50 ms old, which taken as tick-time
                # velocities put the fitted drag 10-15 % off one flight in six.
                now = fleet.time
                ident.observe(now, velocity, u if velocity is not None else None,
                              age=None if sampled_at is None else now - sampled_at)
                await fleet.sleep(DT)
    finally:
        gcs.close()
    model = ident.fit()
    for axis in model.axes[:2]:
        assert axis.identified
        assert axis.gain == pytest.approx(1.1, rel=0.1)
        assert axis.drag_per_s == pytest.approx(0.8, rel=0.1)
        # On the fixes' sample times the dead time is the vehicle's own 0.12 s plus what the
        # test does not measure as uplink: a setpoint waits for the stub's scheduler, which
        # runs every 10 ms of wall time (20 ms simulated at time scale 2), up to two of those
        # periods as the test's ticks and the scheduler's interleave, and a physics step.
        # Measured 0.12-0.16 s over 16 flights (on tick times it was 0.12-0.27 s).
        assert 0.12 - 0.01 <= axis.dead_time_s <= 0.12 + 2 * 0.02 + 0.02


def test_a_non_finite_velocity_never_becomes_a_nan_setpoint() -> None:
    models = VehicleModels(DT)
    assert models.command(1, (0.5, 0.0, 0.0), (math.nan, 0.0, 0.0), "px4") == (0.5, 0.0, 0.0)
    v = np.linspace(0.0, 1.0, 101)
    v[40] = math.inf
    assert fit_axis(np.sin(np.arange(100)), v, DT) is None


class _Seen:
    def __init__(self, p, v, autopilot: str = "px4") -> None:
        self.position, self.velocity, self.autopilot = tuple(p), tuple(v), autopilot


def closed_loop(spec: str, seconds: float = 30.0, noise: float = 0.0, kd: float = 0.8,
                background: bool = False):
    """A PD controller (damping ``kd`` per s, less than PX4's default 1 /s of drag) flying a
    stub point mass through ``VehicleModels.command`` as the loop does, a_max 3: hover, climb
    3 m at 1 m/s, then north at 1.5 m/s. Returns (models, max true speed, final error)."""
    from sim_sitl_stub.dynamics import VelocityNoise

    pm = PointMass(DynamicsParams(), position=(0.0, 0.0, -50.0), response=parse_response(spec))
    err = VelocityNoise(noise, 0.8, 3)
    models = VehicleModels(DT, background=background)
    t, top = 0.0, 0.0
    ref = [0.0, 0.0, -50.0]
    for k in range(round(seconds / DT)):
        v_ref = [1.5 if t >= 6.0 else 0.0, 0.0, -1.0 if 2.0 <= t < 5.0 else 0.0]
        ref = [ref[i] + v_ref[i] * DT for i in range(3)]
        v_seen = [x + e for x, e in zip(pm.v, err.sample(t), strict=True)]
        a = [1.0 * (ref[i] - pm.p[i]) + kd * (v_ref[i] - v_seen[i]) for i in range(3)]
        norm = math.sqrt(sum(x * x for x in a))
        a = [x * min(1.0, 3.0 / norm) for x in a] if norm > 0 else a
        cmd = models.command(1, a, v_seen, "px4", 3.0)
        # the plan's a_max plus the drag term, itself at most DRAG_TERM_MAX * a_max
        assert math.sqrt(sum(x * x for x in cmd)) <= (1.0 + DRAG_TERM_MAX) * 3.0 + 1e-9
        models.observe(t, {1: _Seen(pm.p, v_seen)}, {1: cmd})
        for _ in range(20):
            pm.step((0.0, 0.0, 0.0), cmd)
        t += DT
        top = max(top, math.sqrt(sum(x * x for x in pm.v)))
        assert top < 50.0, (k, pm.v)
    final = math.sqrt(sum((ref[i] - pm.p[i]) ** 2 for i in range(3)))
    return models, top, final


def test_a_vehicle_without_the_default_drag_is_caught_and_flown_without_inversion() -> None:
    # An ideal vehicle (no drag) reporting itself as PX4: inverting PX4's default 1 /s is
    # positive velocity feedback, which this controller's damping cannot beat (it diverged
    # by kilometres in the service). The check rejects the moving axes and the flight is sane.
    models, top, final = closed_loop("ideal")
    status = models.check_status(1)
    assert status[0] == "rejected" and status[2] == "rejected"
    # No drag compensation any more (or an identified drag near 0, which is the same).
    assert math.hypot(*models.command(1, (0.0, 0.0, 0.0), (1.5, 0.0, 1.0), "px4", 3.0)) < 0.4
    body = models.to_json(1, "px4")["axes"]["down"]
    assert body["check"] in ("rejected", "confirmed") and "check_residual_m_s" in body
    assert top < 3.0 and final < 0.5, (top, final)


def test_the_default_model_of_an_honest_px4_is_confirmed_and_never_rejected() -> None:
    for seed_noise in (0.0, 0.2):
        models, top, final = closed_loop("preset=px4", noise=seed_noise)
        status = models.check_status(1)
        assert "rejected" not in status and status[0] == status[2] == "confirmed", status
        assert final < 0.5 and top < 2.5, (seed_noise, top, final)


def test_without_the_check_the_ideal_vehicle_overshoots_past_v_max(monkeypatch) -> None:
    # What the check prevents: the same flight with the default inverted in full regardless
    # overshoots past the 3 m/s speed limit (the a_max bounds alone keep it from running away).
    from service.control import model_check

    monkeypatch.setitem(model_check.FRACTION, "checking", 1.0)
    monkeypatch.setattr(model_check, "MIN_SEPARATION", math.inf)   # never decides
    _, top, _ = closed_loop("ideal")
    assert top > 3.5


@pytest.mark.e2e
@pytest.mark.timeout(120)
async def test_identification_through_the_bridge_uses_its_fix_ages(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The product's path: the bridge's fix ages (its TIMESYNC clock offset) and uplink latency
    feed the fits VehicleModels.observe runs from the snapshots; the dead time comes out the
    vehicle's own and the drag within 10 %."""
    from mavlink_bridge import Bridge, BridgeConfig
    from service.control import identification

    on_sample_times: list[bool] = []

    def recorded(*args: object) -> object:
        on_sample_times.append(len(args) == 5 and args[4] is not None)
        return fit_axis(*args)

    monkeypatch.setattr(identification, "fit_axis", recorded)
    port = free_udp_base_port(1)
    scale = 2.0
    config = StubConfig(ready_after_s=0.5, time_scale=scale, response=parse_response(KNOWN))
    rng = random.Random(11)
    models = VehicleModels(DT, background=False)
    ages: list[float] = []
    async with StubFleet(1, config, gcs_port=port) as fleet, \
            Bridge(BridgeConfig(links=(f"udpin://127.0.0.1:{port}",), origin=config.home,
                                time_scale=scale)) as bridge:
        (s,) = await bridge.wait_for_vehicles(1, timeout_s=10)
        deadline = time.monotonic() + 20
        while not (await bridge.for_all("arm", [s]))[s].ok:
            assert time.monotonic() < deadline, "arming refused"
            await asyncio.sleep(0.2)
        assert (await bridge.for_all("takeoff", [s], altitude_m=15.0))[s].ok
        await fleet.wait_until(lambda: fleet.vehicles[0].state.mode == "AUTO.LOITER", 40.0)
        for _ in range(12):
            bridge.send_acceleration(s, (0.0, 0.0, 0.0))
            await fleet.sleep(DT)
        assert (await bridge.for_all("set_offboard", [s]))[s].ok
        u = (0.0, 0.0, 0.0)
        for k in range(140):
            st = bridge.snapshot()[s]
            if k % 5 == 0:
                u = excitation(rng, list(st.velocity))
                u = (u[0], u[1], 0.3 * u[2])                        # stay airborne
            bridge.send_acceleration(s, u)
            if st.fix_age_s is not None:
                ages.append(st.fix_age_s)
            models.observe(bridge.vehicle_time(), {s: st}, {s: u})
            await fleet.sleep(DT)
    models.close()
    assert len(ages) == 140 and max(ages) < 0.2            # the clock offset was known
    assert on_sample_times and all(on_sample_times)
    for axis in models.model(s, "px4").axes[:2]:
        assert axis.identified
        assert axis.gain == pytest.approx(1.1, rel=0.1)
        assert axis.drag_per_s == pytest.approx(0.8, rel=0.1)
        # On the bridge's clock (continuous, unlike the stub fleet's 10 ms steps) the vehicle's
        # own 0.12 s: 0.114-0.130 s over 8 flights, D 0.78-0.82, K 1.09-1.12.
        assert 0.12 - 0.015 <= axis.dead_time_s <= 0.12 + 0.03
