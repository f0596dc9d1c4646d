"""sim_sitl_stub.response: each personality's response to acceleration setpoints against the
measured table (/work/shared/PROTOCOL.md "Measured response", docs/vehicle-model.md)."""

import itertools
import math
from dataclasses import replace

import pytest

from sim_sitl_stub import StubConfig, StubConfigError
from sim_sitl_stub.dynamics import DynamicsParams, PointMass, VelocityNoise
from sim_sitl_stub.response import (
    ARDUPILOT_RESPONSE,
    PX4_RESPONSE,
    AxisResponse,
    ResponseModel,
    parse_response,
    preset,
)

DT = 1.0 / 200.0


def profile(model: ResponseModel | None, axis: int = 0, seconds: float = 7.0) -> list[float]:
    """Velocity on ``axis`` under +1 m/s² for 2 s, -1 for 2 s, then 0 (an acceleration-only
    setpoint, i.e. the open-loop part of the command), from a hover at 50 m."""
    pm = PointMass(DynamicsParams(dt=DT), position=(0.0, 0.0, -50.0), response=model)
    out = []
    for k in range(round(seconds / DT)):
        t = k * DT
        c = [0.0, 0.0, 0.0]
        c[axis] = 1.0 if t < 2.0 else (-1.0 if t < 4.0 else 0.0)
        if model is None:
            pm.step((c[0], c[1], c[2]))
        else:
            pm.step((0.0, 0.0, 0.0), (c[0], c[1], c[2]))
        out.append(pm.v[axis])
    return out


def step_accel_peak(model: ResponseModel) -> float:
    pm = PointMass(DynamicsParams(dt=DT), position=(0.0, 0.0, -50.0), response=model)
    peak = 0.0
    for _ in range(round(1.5 / DT)):
        pm.step((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
        peak = max(peak, pm.thrust[0])
    return peak


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_px4_is_open_loop_against_drag_peak_within_the_measured_range(axis: int) -> None:
    # Drift off: the measured peak is of the commanded response alone.
    v = profile(replace(PX4_RESPONSE, drift_accel=0.0), axis)
    assert 0.84 * 0.9 <= max(v) <= 0.90 * 1.1
    assert 0.84 <= max(v) <= 0.90 or axis == 2  # horizontal: inside the measured range itself
    assert abs(v[-1]) < 0.05  # drag: nothing left


def test_px4_drifts_at_zero_command_like_the_measured_hold() -> None:
    pm = PointMass(DynamicsParams(dt=DT), position=(0.0, 0.0, -50.0), response=PX4_RESPONSE)
    speeds = []
    for k in range(round(30.0 / DT)):
        pm.step((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        if k * DT > 10.0:
            speeds.append(math.hypot(pm.v[0], pm.v[1]))
    assert min(speeds) >= 0.10 and max(speeds) <= 0.23
    assert abs(pm.v[2]) < 1e-9 and pm.p[2] == pytest.approx(-50.0)  # altitude held


def test_ardupilot_jerk_limit_peak_overshoot_and_leftover_match_the_table() -> None:
    v = profile(ARDUPILOT_RESPONSE)
    assert max(v) == pytest.approx(2.03, rel=0.1)
    assert v[-1] == pytest.approx(0.18, rel=0.1)  # keeps the leftover velocity
    assert v[-1] == pytest.approx(v[round(5.0 / DT)], abs=1e-3)  # ... and holds it
    overshoot = step_accel_peak(ARDUPILOT_RESPONSE) - 1.0
    assert 0.13 * 0.9 <= overshoot <= 0.15 * 1.1


def test_ideal_is_the_first_order_lag_peak_1_89() -> None:
    v = profile(None)
    assert max(v) == pytest.approx(1.89, rel=0.01)
    assert abs(v[-1]) < 1e-6


def test_stub_config_picks_the_personality_default_unless_ideal_or_explicit() -> None:
    assert StubConfig().response_for("px4") is PX4_RESPONSE
    assert StubConfig().response_for("ardupilot") is ARDUPILOT_RESPONSE
    assert StubConfig(ideal=True).response_for("px4") is None
    custom = parse_response("gain=1.2,drag=0.5")
    assert StubConfig(response=custom).response_for("ardupilot") is custom


def test_parse_response_sets_both_axes_or_one_and_starts_from_a_preset() -> None:
    m = parse_response("gain=1.0,drag=0.8,dead_time=0.12,tau=0.05,jerk=6,v.drag=0.3")
    assert m.horizontal == AxisResponse(1.0, 0.05, 0.12, 0.8, 6.0)
    assert m.vertical.drag_per_s == 0.3 and m.vertical.dead_time_s == 0.12
    assert m.drift_accel == 0.0 and m.velocity_noise == 0.0
    based = parse_response("preset=px4,noise=0")
    assert based.horizontal == PX4_RESPONSE.horizontal and based.velocity_noise == 0.0
    assert parse_response("ardupilot") is preset("ardupilot")


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("gain=abc", "gain"),
        ("gain=0", "gain"),
        ("drag=-1", "drag"),
        ("tau=0", "tau"),
        ("jerk=0", "jerk"),
        ("dead_time=5", "dead_time"),
        ("wobble=1", "wobble"),
        ("x.gain=1", "x.gain"),
        ("gain", "gain"),
        ("preset=betaflight", "betaflight"),
        ("noise=-0.1", "noise"),
    ],
)
def test_parse_response_errors_name_the_key(text: str, field: str) -> None:
    with pytest.raises(StubConfigError, match=field):
        parse_response(text)


def test_response_with_dead_time_is_a_pure_delay_of_the_ideal_lag() -> None:
    # Ring buffer: the delayed model's velocity is the undelayed one shifted by L exactly.
    base = parse_response("tau=0.1")
    delayed = parse_response("tau=0.1,dead_time=0.25")
    v0, v1 = profile(base, seconds=5.0), profile(delayed, seconds=5.0)
    shift = round(0.25 / DT)
    assert max(abs(a - b) for a, b in zip(v0[:-shift], v1[shift:], strict=True)) < 1e-12


def test_velocity_noise_is_correlated_with_the_configured_rms() -> None:
    noise = VelocityNoise(0.2, 0.8, seed=3)
    xs = [noise.sample(k * 0.05)[0] for k in range(20000)]
    rms = math.sqrt(sum(x * x for x in xs) / len(xs))
    assert rms == pytest.approx(0.2, rel=0.15)
    lag1 = sum(a * b for a, b in itertools.pairwise(xs)) / sum(x * x for x in xs)
    assert lag1 == pytest.approx(math.exp(-0.05 / 0.8), abs=0.05)  # not white
