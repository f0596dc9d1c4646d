"""The vehicle model's message handlers (no I/O)."""

import os

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.clock import ManualClock
from mavlink_bridge.codec import MSG_ID
from mavlink_bridge.frames import LocalTangentPlane
from mavlink_bridge.vehicle import FleetFrame, VehicleRecord

ORIGIN = (47.0, 8.0, 500.0)


def _apply(rec: VehicleRecord, msg) -> list:
    return rec.handle(MSG_ID[msg.get_type()], msg)


def _rec() -> VehicleRecord:
    return VehicleRecord(1, "test", FleetFrame(ORIGIN))


def test_heartbeat_events_on_change_only() -> None:
    rec = _rec()
    hb = mavlink.MAVLink_heartbeat_message(2, 3, 1 | 128, 4, 4, 3)
    ev = _apply(rec, hb)
    assert [k for k, _ in ev] == ["mode_changed", "armed_changed"]
    assert (rec.autopilot.name, rec.mode, rec.armed) == ("ardupilot", "GUIDED", True)
    assert _apply(rec, hb) == []
    ev = _apply(rec, mavlink.MAVLink_heartbeat_message(2, 3, 1, 9, 4, 3))
    assert ev == [("mode_changed", {"old": "GUIDED", "new": "LAND", "custom_mode": 9}),
                  ("armed_changed", {"armed": False})]


@pytest.mark.parametrize(("value", "name"), [(0, "unknown"), (1, "on_ground"), (2, "in_air"),
                                             (3, "takeoff"), (4, "landing"), (9, "unknown")])
def test_landed_state(value: int, name: str) -> None:
    rec = _rec()
    _apply(rec, mavlink.MAVLink_extended_sys_state_message(0, value))
    assert rec.landed_state == name


def test_battery_from_sys_status_and_battery_status() -> None:
    rec = _rec()
    _apply(rec, mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0))
    assert rec.battery_voltage is None and rec.battery_remaining is None
    cells = [4000, 4100, 4050] + [0xFFFF] * 7
    _apply(rec, mavlink.MAVLink_battery_status_message(0, 0, 0, 0, cells, 0, 0, 0, 55))
    assert rec.battery_voltage == pytest.approx(12.15) and rec.battery_remaining == 55


def test_local_offset_estimate_corrects_for_time_skew() -> None:
    rec = _rec()
    plane = LocalTangentPlane.from_origin(ORIGIN)
    lat, lon, alt = plane.to_geodetic(20.0, 5.0, -10.0)
    # GLOBAL at t=1.05 s, LOCAL at t=1.00 s (late); moving north at 2 m/s.
    _apply(rec, mavlink.MAVLink_global_position_int_message(
        1050, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 10000, 200, 0, 0, 0))
    _apply(rec, mavlink.MAVLink_local_position_ned_message(1000, 9.9, 0.0, -10.0, 2.0, 0.0, 0.0))
    assert rec.position == pytest.approx((20.0, 5.0, -10.0), abs=0.01)
    assert rec.local_offset == pytest.approx((10.0, 5.0, 0.0), abs=0.02)
    assert rec.to_local((11.0, 6.0, -3.0)) == pytest.approx((1.0, 1.0, -3.0), abs=0.02)


def test_no_fix_positions_set_neither_position_nor_fleet_origin() -> None:
    # ArduPilot streams GLOBAL_POSITION_INT / HOME_POSITION with lat = lon = 0 before its EKF
    # has an origin; a bridge without a configured origin must not put the fleet at (0, 0).
    frame = FleetFrame(None)
    rec = VehicleRecord(1, "test", frame)
    _apply(rec, mavlink.MAVLink_global_position_int_message(100, 0, 0, 0, 0, 0, 0, 0, 0))
    _apply(rec, mavlink.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, 0.0, [1, 0, 0, 0],
                                                      0, 0, 0))
    _apply(rec, mavlink.MAVLink_global_position_int_message(
        100, 950_000_000, 80_000_000, 0, 0, 0, 0, 0, 0))  # 95 deg: out of range
    assert rec.position is None and rec.home is None and frame.plane is None
    assert rec.no_fix_positions == 2
    _apply(rec, mavlink.MAVLink_global_position_int_message(
        200, 470_000_000, 80_000_000, 500_000, 0, 0, 0, 0, 0))
    assert frame.plane is not None and frame.plane.origin == pytest.approx(ORIGIN)
    assert rec.position == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


def test_statustext_event() -> None:
    rec = _rec()
    ev = _apply(rec, mavlink.MAVLink_statustext_message(4, b"PreArm: EKF not ready"))
    assert ev == [("statustext", {"severity": 4, "text": "PreArm: EKF not ready"})]


def test_state_copy_is_immutable_and_current() -> None:
    rec = _rec()
    s1 = rec.state()
    _apply(rec, mavlink.MAVLink_heartbeat_message(2, 12, 1, 6 << 16, 4, 3))
    assert s1.mode == "UNKNOWN" and rec.state().mode == "OFFBOARD"


def test_fixes_stamped_with_their_sample_time_on_the_gcs_clock() -> None:
    clock = ManualClock(100.0)
    rec = VehicleRecord(1, "test", FleetFrame(ORIGIN), clock=clock)
    plane = LocalTangentPlane.from_origin(ORIGIN)
    lat, lon, alt = plane.to_geodetic(1.0, 2.0, -10.0)

    def fix(boot_ms: int):
        return mavlink.MAVLink_global_position_int_message(
            boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 10000, 0, 0, 0, 0)

    st = rec.state()
    assert st.fix_time is None and not st.clock_source
    # Sampled at boot 5.000 s, arrived at GCS 100.25 s; one ATTITUDE came through faster.
    _apply(rec, mavlink.MAVLink_attitude_message(4900, 0.0, 0.0, 0.0, 0, 0, 0))  # at 100.0
    clock.advance(0.25)
    _apply(rec, fix(5000))
    clock.advance(0.05)
    st = rec.state()
    assert st.clock_source == "envelope" and st.clock_offset_s == pytest.approx(95.1)
    assert st.fix_time == pytest.approx(100.1) and st.latency_s == pytest.approx(0.15)
    assert st.fix_age_s == pytest.approx(0.2)
    # TIMESYNC: only the reply to a request we sent counts (ts1 echoed, tc1 = boot time, ns).
    rec.note_timesync_request(100_300_000_000)
    clock.advance(0.2)
    _apply(rec, mavlink.MAVLink_timesync_message(5_100_000_000, 999))     # someone else's
    assert rec.state().clock_source == "envelope"
    _apply(rec, mavlink.MAVLink_timesync_message(5_300_000_000, 100_300_000_000))
    st = rec.state()
    # RTT 0.2 s, stamped at boot 5.3 s half way: offset 95.1, uplink 0.1 s.
    assert st.clock_source == "timesync" and st.uplink_latency_s == pytest.approx(0.1)
    assert st.clock_offset_s == pytest.approx(95.1)
    clock.advance(0.5)                  # the same reply again, late (a duplicate): not a round trip
    _apply(rec, mavlink.MAVLink_timesync_message(5_300_000_000, 100_300_000_000))
    assert rec.clock_sync.estimate().rtt_s == pytest.approx(0.2)
