"""Autopilot personalities driven without sockets: a StubVehicle stepped on a hand-held clock."""

import math

import pytest

from sim_sitl_stub import StubConfig
from sim_sitl_stub.control import Setpoint
from sim_sitl_stub.personality import ACCEPTED, DENIED, FAILED, TEMPORARILY_REJECTED
from sim_sitl_stub.vehicle import StubVehicle

ACCEL_ONLY = 3135


class Clock:
    def __init__(self) -> None:
        self.now = 0.0


def make(autopilot: str, **config: object) -> tuple[StubVehicle, Clock]:
    clock = Clock()
    cfg = StubConfig(autopilot=autopilot, **{"ready_after_s": 0.0, **config})  # type: ignore[arg-type]
    home = cfg.home
    return StubVehicle(0, cfg, autopilot, home, ("127.0.0.1", 9), clock), clock


def run(
    v: StubVehicle,
    clock: Clock,
    seconds: float,
    setpoint_hz: float = 0.0,
    accel: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> None:
    """Advance ``seconds`` of simulated time, optionally feeding acceleration setpoints."""
    end = clock.now + seconds
    next_sp = clock.now
    while clock.now < end - 1e-9:
        if setpoint_hz and clock.now >= next_sp - 1e-9:
            sp = Setpoint.from_fields(clock.now, ACCEL_ONLY, (0, 0, 0), (0, 0, 0), accel)
            v.autopilot.on_setpoint(sp, clock.now)
            next_sp += 1.0 / setpoint_hz
        clock.now = round(clock.now + 0.01, 9)
        v.advance(clock.now)


def airborne_px4(alt: float = 3.0) -> tuple[StubVehicle, Clock]:
    v, clock = make("px4")
    ap = v.autopilot
    assert ap.arm(clock.now) == ACCEPTED
    assert ap.takeoff((math.nan,) * 6 + (v.home[2] + alt,), clock.now) == ACCEPTED
    run(v, clock, alt / 1.5 + 3.0)
    assert ap.mode == "AUTO.LOITER"
    return v, clock


@pytest.mark.parametrize(("age_s", "accepted"), [(0.0, True), (0.5, True), (1.1, False)])
def test_px4_offboard_needs_a_setpoint_younger_than_com_of_loss_t(
    age_s: float, accepted: bool
) -> None:
    # One setpoint is enough, as on PX4 (offboardCheck.cpp data_is_recent): MAVSDK's pattern.
    v, clock = airborne_px4()
    sp = Setpoint.from_fields(clock.now, ACCEL_ONLY, (0, 0, 0), (0, 0, 0), (0.0, 0.0, 0.0))
    v.autopilot.on_setpoint(sp, clock.now)
    run(v, clock, age_s)
    result = v.autopilot.set_mode(1, 6, 0, clock.now)
    assert (result == ACCEPTED) is accepted
    assert (v.autopilot.mode == "OFFBOARD") is accepted


def test_px4_offboard_after_a_stale_stream_is_denied() -> None:
    v, clock = airborne_px4()
    run(v, clock, 1.5, setpoint_hz=10.0)
    run(v, clock, 1.1)  # stream stopped over a second ago
    assert v.autopilot.set_mode(1, 6, 0, clock.now) == DENIED


def test_px4_offboard_armed_later_follows_the_stream() -> None:
    v, clock = make("px4")
    run(v, clock, 1.2, setpoint_hz=10.0, accel=(0.0, 0.0, -1.0))
    assert v.autopilot.set_mode(1, 6, 0, clock.now) == ACCEPTED  # allowed disarmed, as PX4
    run(v, clock, 0.5, setpoint_hz=10.0, accel=(0.0, 0.0, -1.0))
    assert v.pm.p[2] == 0.0  # disarmed: motors off
    assert v.autopilot.arm(clock.now) == ACCEPTED
    run(v, clock, 1.0, setpoint_hz=10.0, accel=(0.0, 0.0, -1.0))
    assert v.pm.v[2] < -0.5


def test_px4_preflight_auto_disarm_and_its_parameter() -> None:
    v, clock = make("px4")
    ap = v.autopilot
    ap.arm(clock.now)
    run(v, clock, 9.5)
    assert ap.armed
    run(v, clock, 1.0)
    assert not ap.armed  # COM_DISARM_PRFLT = 10 s
    ap.params.set("COM_DISARM_PRFLT", -1.0)
    ap.arm(clock.now)
    run(v, clock, 15.0)
    assert ap.armed


def test_disarm_refused_in_the_air_unless_forced_then_it_falls() -> None:
    v, clock = airborne_px4()
    ap = v.autopilot
    assert ap.disarm(clock.now) == DENIED
    assert ap.disarm(clock.now, force=True) == ACCEPTED
    run(v, clock, 0.5)
    assert v.pm.v[2] > 2.0  # falling
    run(v, clock, 2.0)
    assert v.pm.landed and v.pm.p[2] == 0.0


def test_px4_arming_reply_before_ready() -> None:
    v, clock = make("px4", ready_after_s=1.0)
    assert v.autopilot.arm(clock.now) == TEMPORARILY_REJECTED
    run(v, clock, 1.0)
    assert v.autopilot.arm(clock.now) == ACCEPTED


def test_px4_rtl_returns_home_and_lands() -> None:
    v, clock = airborne_px4()
    ap = v.autopilot
    ap.params.set("RTL_RETURN_ALT", 5.0)
    v.pm.p[0], v.pm.p[1] = 8.0, -6.0  # displaced 10 m from home
    ap.hold()
    assert ap.set_mode(1, 4, 5, clock.now) == ACCEPTED  # AUTO.RTL
    assert ap.mode == "AUTO.RTL"
    run(v, clock, 3.0)
    assert v.pm.p[2] == pytest.approx(-5.0, abs=0.2)  # climbed to the return altitude first
    run(v, clock, 20.0)
    assert not ap.armed and v.pm.landed
    assert math.hypot(v.pm.p[0], v.pm.p[1]) < 0.3


def test_px4_mode_numbers() -> None:
    v, clock = make("px4")
    ap = v.autopilot
    assert ap.set_mode(1, 3, 0, clock.now) == ACCEPTED and ap.mode == "POSCTL"
    assert ap.custom_mode == 3 << 16
    assert ap.set_mode(1, 4, 4, clock.now) == DENIED  # AUTO.MISSION without a mission
    assert ap.set_mode(1, 9, 0, clock.now) != ACCEPTED
    assert ap.set_mode(0, 3, 0, clock.now) != ACCEPTED  # custom-mode flag missing


def test_ardupilot_guided_accel_persists_until_guid_timeout() -> None:
    v, clock = make("ardupilot")
    ap = v.autopilot
    ap.set_mode(1, 4, 0, clock.now)
    ap.arm(clock.now)
    assert ap.takeoff((0,) * 6 + (4.0,), clock.now) == ACCEPTED
    run(v, clock, 5.0)
    ap.params.set("GUID_TIMEOUT", 1.0)
    run(v, clock, 0.5, setpoint_hz=10.0, accel=(2.0, 0.0, 0.0))
    run(v, clock, 0.8)  # within the timeout: still accelerating
    assert v.pm.v[0] > 2.0
    run(v, clock, 4.0)  # past it: braked to a hover
    assert math.sqrt(sum(c * c for c in v.pm.v)) < 0.1
    assert ap.mode == "GUIDED" and ap.armed


def test_ardupilot_force_set_is_rejected() -> None:
    v, clock = make("ardupilot")
    ap = v.autopilot
    ap.set_mode(1, 4, 0, clock.now)
    ap.arm(clock.now)
    ap.takeoff((0,) * 6 + (3.0,), clock.now)
    run(v, clock, 4.0)
    sp = Setpoint.from_fields(clock.now, ACCEL_ONLY | 512, (0, 0, 0), (0, 0, 0), (3.0, 0, 0))
    ap.on_setpoint(sp, clock.now)
    run(v, clock, 0.5)
    assert abs(v.pm.v[0]) < 0.05


def test_ardupilot_force_set_with_acceleration_drops_the_running_target() -> None:
    # ArduCopter re-initialises GUIDED on FORCE_SET + acceleration: the copter that was
    # following an acceleration target stops and holds, still in GUIDED.
    v, clock = make("ardupilot")
    ap = v.autopilot
    ap.set_mode(1, 4, 0, clock.now)
    ap.arm(clock.now)
    ap.takeoff((0,) * 6 + (3.0,), clock.now)
    run(v, clock, 4.0)
    run(v, clock, 1.0, setpoint_hz=10.0, accel=(1.0, 0.0, 0.0))
    assert v.pm.v[0] > 0.5
    sp = Setpoint.from_fields(clock.now, ACCEL_ONLY | 512, (0, 0, 0), (0, 0, 0), (1.0, 0, 0))
    ap.on_setpoint(sp, clock.now)
    run(v, clock, 2.5)  # within GUID_TIMEOUT (3 s): only the FORCE_SET can have stopped it
    assert math.sqrt(sum(c * c for c in v.pm.v)) < 0.1
    assert ap.mode == "GUIDED" and ap.armed
    # FORCE_SET with the acceleration ignored (a position target) is accepted.
    p = v.pm.p
    sp = Setpoint.from_fields(clock.now, 3576 | 512, (p[0] + 2.0, p[1], p[2]), (0, 0, 0), (0, 0, 0))
    ap.on_setpoint(sp, clock.now)
    run(v, clock, 5.0)
    assert v.pm.p[0] == pytest.approx(sp.position[0], abs=0.1)


def test_ardupilot_takeoff_refused_when_flying_or_nan() -> None:
    v, clock = make("ardupilot")
    ap = v.autopilot
    ap.set_mode(1, 4, 0, clock.now)
    ap.arm(clock.now)
    assert ap.takeoff((0,) * 6 + (math.nan,), clock.now) == FAILED
    assert ap.takeoff((0,) * 6 + (3.0,), clock.now) == ACCEPTED
    run(v, clock, 1.0)
    assert ap.takeoff((0,) * 6 + (3.0,), clock.now) == FAILED  # already airborne
