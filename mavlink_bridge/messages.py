"""Pure builders of every message the bridge sends; tests check their bytes.

No I/O and no state: each returns a pymavlink message object (typed as
:class:`mavlink_bridge.types.Message`) for :class:`codec.Encoder`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from .codec import mavlink
from .types import Message

NAN = float("nan")
MAV_FRAME_LOCAL_NED: int = mavlink.MAV_FRAME_LOCAL_NED            # 1
# SET_POSITION_TARGET_LOCAL_NED type_mask bits are "ignore" bits (PROTOCOL.md).
TYPE_MASK_ACCELERATION = 3135   # 0x0C3F: use afx afy afz only; never FORCE_SET (512)
TYPE_MASK_POSITION = 3576       # 0x0DF8: use x y z only
MAV_TYPE_GCS: int = mavlink.MAV_TYPE_GCS                            # 6
MAV_AUTOPILOT_INVALID: int = mavlink.MAV_AUTOPILOT_INVALID          # 8
MAV_CMD_SET_MESSAGE_INTERVAL: int = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
MAV_CMD_REQUEST_MESSAGE: int = mavlink.MAV_CMD_REQUEST_MESSAGE      # 512
MAV_CMD_DO_SET_MODE: int = mavlink.MAV_CMD_DO_SET_MODE              # 176
MAV_CMD_COMPONENT_ARM_DISARM: int = mavlink.MAV_CMD_COMPONENT_ARM_DISARM  # 400
MAV_CMD_NAV_TAKEOFF: int = mavlink.MAV_CMD_NAV_TAKEOFF              # 22
MAV_CMD_NAV_LAND: int = mavlink.MAV_CMD_NAV_LAND                    # 21
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1


def _finite3(name: str, v: Sequence[float]) -> tuple[float, float, float]:
    try:
        x, y, z = (float(c) for c in v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers (NED), got {v!r}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name} must be finite, got ({x}, {y}, {z})")
    return x, y, z


def gcs_heartbeat() -> Message:
    """The 1 Hz GCS heartbeat: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE."""
    msg: Message = mavlink.MAVLink_heartbeat_message(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0,
                                                     mavlink.MAV_STATE_ACTIVE, 3)
    return msg


def timesync_request(ts1_ns: int) -> Message:
    """TIMESYNC request: ``tc1 = 0``, our clock in ``ts1`` (ns); the autopilot answers with its
    own clock in ``tc1`` and ``ts1`` echoed."""
    msg: Message = mavlink.MAVLink_timesync_message(0, int(ts1_ns))
    return msg


def command_long(target_system: int, target_component: int, command: int,
                 params: Sequence[float] = (), confirmation: int = 0,
                 ) -> Message:
    """COMMAND_LONG with up to 7 params (missing ones 0); ``confirmation`` counts resends."""
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    if len(p) != 7:
        raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
    msg: Message = mavlink.MAVLink_command_long_message(target_system, target_component, command,
                                                        confirmation & 0xFF, *p)
    return msg


def set_message_interval_params(message_id: int, rate_hz: float) -> tuple[float, ...]:
    """MAV_CMD_SET_MESSAGE_INTERVAL params: message id, interval µs (-1 disables)."""
    if rate_hz < 0 or not math.isfinite(rate_hz):
        raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz}")
    interval_us = -1.0 if rate_hz == 0 else round(1e6 / rate_hz)
    return (float(message_id), float(interval_us))


def request_message_params(message_id: int) -> tuple[float, ...]:
    return (float(message_id),)


def arm_params(arm: bool) -> tuple[float, ...]:
    return (1.0 if arm else 0.0,)


def acceleration_setpoint(target_system: int, time_boot_ms: int, accel_ned: Sequence[float],
                          target_component: int = 1,
                          ) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED carrying only an acceleration (type_mask 3135, LOCAL_NED).

    Raises ValueError for NaN/inf: a non-finite acceleration must never leave the GCS.
    """
    ax, ay, az = _finite3("accel_ned", accel_ned)
    msg: Message = mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, MAV_FRAME_LOCAL_NED,
        TYPE_MASK_ACCELERATION, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ax, ay, az, 0.0, 0.0)
    return msg


def position_setpoint(target_system: int, time_boot_ms: int, position_local_ned: Sequence[float],
                      target_component: int = 1,
                      ) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED position-only (type_mask 3576) in the vehicle's LOCAL_NED."""
    x, y, z = _finite3("position_local_ned", position_local_ned)
    msg: Message = mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, MAV_FRAME_LOCAL_NED,
        TYPE_MASK_POSITION, x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return msg
