"""service.control.identification: the response model recovered from commands and velocities."""

import math
import random

import numpy as np
import pytest

from service.control.identification import (
    DEFAULTS,
    ResponseIdentifier,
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
    a = models.command(1, (0.5, 0.0, -0.2), (1.5, 0.0, 0.0), "px4")
    assert a == pytest.approx(((0.5 + 1.0 * 1.5) / 1.0, 0.0, -0.2))
    a = models.command(2, (1.05, 0.0, 0.0), (1.0, 0.0, 0.0), "ardupilot")
    assert a == pytest.approx((1.0, 0.0, 0.0))           # K 1.05, no drag
    assert math.hypot(*models.command(1, (3.0, 3.0, 0.0), (2.0, 2.0, 0.0), "px4", 4.0)) == (
        pytest.approx(4.0))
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


def test_vehicle_models_observe_fits_one_axis_per_tick_and_identifies() -> None:
    models = VehicleModels(DT)
    t, u, v = flown(KNOWN)
    for k in range(len(t)):
        models.observe(float(t[k]), {7: _State(tuple(v[k]))}, {7: tuple(u[k])})
    model = models.model(7)
    assert model.identified
    assert_close(model.axes[0], TRUTH)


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
            velocity = None
            u = (0.0, 0.0, 0.0)
            for k in range(140):
                for msg in gcs.poll():
                    if msg.get_type() == "LOCAL_POSITION_NED":
                        velocity = (msg.vx, msg.vy, msg.vz)
                if k % 5 == 0 and velocity is not None:
                    u = excitation(rng, list(velocity))
                    u = (u[0], u[1], 0.3 * u[2])                        # stay airborne
                gcs.send_accel(1, u)
                ident.observe(fleet.time, velocity, u if velocity is not None else None)
                await fleet.sleep(DT)
    finally:
        gcs.close()
    model = ident.fit()
    for axis in model.axes[:2]:
        assert axis.identified
        assert axis.gain == pytest.approx(1.1, rel=0.1)
        assert axis.drag_per_s == pytest.approx(0.8, rel=0.1)
        # Through the link the dead time seen is the vehicle's plus the age of the velocity
        # sample (LOCAL_POSITION_NED at 20 Hz, read at the tick) and the setpoint's wait for
        # the next physics step: the vehicle's 0.12 s plus at most a telemetry period and a tick.
        assert 0.12 - 0.01 <= axis.dead_time_s <= 0.12 + 0.05 + DT


def test_a_non_finite_velocity_never_becomes_a_nan_setpoint() -> None:
    models = VehicleModels(DT)
    assert models.command(1, (0.5, 0.0, 0.0), (math.nan, 0.0, 0.0), "px4") == (0.5, 0.0, 0.0)
    v = np.linspace(0.0, 1.0, 101)
    v[40] = math.inf
    assert fit_axis(np.sin(np.arange(100)), v, DT) is None
