"""Outbound message builders, checked on the encoded bytes (not on pymavlink's objects)."""

import math
import struct

import pytest

from mavlink_bridge import PX4, ArduCopter
from mavlink_bridge.codec import Encoder
from mavlink_bridge.messages import (
    acceleration_setpoint,
    command_long,
    gcs_heartbeat,
    position_setpoint,
    set_message_interval_params,
)

# SET_POSITION_TARGET_LOCAL_NED (84) wire order (sorted by size): time_boot_ms u32, x y z vx vy vz
# afx afy afz yaw yaw_rate f32, type_mask u16, target_system u8, target_component u8, frame u8.
SPT = struct.Struct("<I11fHBBB")
# COMMAND_LONG (76): param1..7 f32, command u16, target_system, target_component, confirmation u8.
CMD = struct.Struct("<7fHBBB")


def _payload(raw: bytes, size: int) -> bytes:
    assert raw[0] == 0xFD, "MAVLink 2 frame expected"
    plen = raw[1]
    body = raw[10:10 + plen]
    return body + bytes(size - plen)  # MAVLink 2 strips trailing zero bytes


def _msgid(raw: bytes) -> int:
    return raw[7] | raw[8] << 8 | raw[9] << 16


def test_acceleration_setpoint_bytes() -> None:
    raw = Encoder(255, 190).encode(acceleration_setpoint(7, 123456, (1.5, -2.0, 0.25)))
    assert _msgid(raw) == 84
    assert (raw[5], raw[6]) == (255, 190)
    fields = SPT.unpack(_payload(raw, SPT.size))
    t, (ax, ay, az), (mask, tsys, tcomp, frame) = fields[0], fields[7:10], fields[12:]
    assert mask == 3135 == 0x0C3F
    assert frame == 1  # MAV_FRAME_LOCAL_NED
    assert (tsys, tcomp) == (7, 1)
    assert t == 123456
    assert (ax, ay, az) == (1.5, -2.0, 0.25)
    assert not mask & 512, "FORCE_SET must never be set with an acceleration"


@pytest.mark.parametrize("bad", [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf), (1, 2)])
def test_acceleration_setpoint_rejects_non_finite(bad: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="accel_ned"):
        acceleration_setpoint(1, 0, bad)


def test_position_setpoint_bytes() -> None:
    raw = Encoder(255, 190).encode(position_setpoint(2, 10, (3.0, -4.0, -10.0)))
    fields = SPT.unpack(_payload(raw, SPT.size))
    assert fields[12] == 3576 and fields[15] == 1
    assert fields[1:4] == (3.0, -4.0, -10.0)


def test_heartbeat_is_gcs() -> None:
    raw = Encoder(255, 190).encode(gcs_heartbeat())
    assert _msgid(raw) == 0
    # HEARTBEAT: custom_mode u32, type, autopilot, base_mode, system_status, mavlink_version u8
    _, typ, ap, *_ = struct.unpack("<IBBBBB", _payload(raw, 9))
    assert (typ, ap) == (6, 8)


def _cmd(spec_params: tuple[float, ...], command: int) -> tuple:
    raw = Encoder(255, 190).encode(command_long(1, 1, command, spec_params, confirmation=2))
    assert _msgid(raw) == 76
    return CMD.unpack(_payload(raw, CMD.size))


def test_set_mode_params_per_autopilot() -> None:
    px4, apm = PX4(), ArduCopter()
    p = _cmd(px4.offboard().params, px4.offboard().command)
    assert p[7] == 176 and p[:3] == (1.0, 6.0, 0.0) and p[10] == 2
    p = _cmd(px4.hold().params, 176)
    assert p[:3] == (1.0, 4.0, 3.0)  # AUTO.LOITER
    p = _cmd(apm.offboard().params, 176)
    assert p[:2] == (1.0, 4.0)      # GUIDED
    assert apm.hold().params[:2] == (1.0, 5.0)   # LOITER
    assert apm.land().params[:2] == (1.0, 9.0)   # LAND mode
    assert px4.land().command == 21              # MAV_CMD_NAV_LAND


def test_takeoff_altitude_conventions() -> None:
    # PX4: param7 AMSL = home altitude + climb; ArduPilot: relative to home.
    assert PX4().takeoff(10.0, 488.0).params[6] == 498.0
    assert ArduCopter().takeoff(10.0, 488.0).params[6] == 10.0
    with pytest.raises(ValueError, match="home altitude"):
        PX4().takeoff(10.0, None)


def test_set_message_interval_params() -> None:
    assert set_message_interval_params(33, 20.0) == (33.0, 50000.0)
    assert set_message_interval_params(33, 0) == (33.0, -1.0)
    with pytest.raises(ValueError, match="rate_hz"):
        set_message_interval_params(33, -1.0)


def test_encoder_sequence_wraps() -> None:
    enc = Encoder(255, 190)
    seqs = [enc.encode(gcs_heartbeat())[4] for _ in range(300)]
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0 and seqs[299] == 43
