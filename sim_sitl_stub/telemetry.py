"""Telemetry of one vehicle: pre-built MAVLink messages refreshed from the state, and the stream
scheduler that honours MAV_CMD_SET_MESSAGE_INTERVAL (all periods in simulated time).

Each stream message object is built once and its fields overwritten before every send, so the
per-message cost is the field update plus pymavlink's ``pack``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .dynamics import PointMass, PositionNoise, VelocityNoise
from .geo import ned_to_geodetic
from .personality import Autopilot

MAV_TYPE_QUADROTOR = 2
BASE_CUSTOM_MODE_ENABLED = 1
BASE_SAFETY_ARMED = 128
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, rate/attitude/yaw/z/xy control, motors, AHRS
SENSORS = 1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 4096 | 8192 | 16384 | 32768 | 0x200000
PREARM_CHECK = 0x10000000
# No fence is configured, so, as ArduPilot's GCS_Common reports it, the geofence bit is neither
# present nor enabled but healthy (not breached): MAVProxy says "fence breach" when it is clear.
GEOFENCE = 0x100000

# EKF_STATUS_REPORT flags: attitude, velocity h/v, position h rel/abs, v abs, predicted h rel/abs
EKF_OK_FLAGS = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512
EKF_INIT_FLAGS = 1

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    # The mission protocol (sim_sitl_stub.mission), as both autopilots advertise it: MAVSDK's
    # mission_raw refuses a vehicle without MISSION_INT.
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
FLIGHT_SW_VERSION = {"px4": (1, 15, 0), "ardupilot": (4, 5, 0)}

BATTERY_CELLS = 4
CELL_FULL_V, CELL_EMPTY_V = 4.2, 3.5
BATTERY_HOVER_CURRENT_A = 18.0
BATTERY_CAPACITY_MAH = 5000.0
UINT16_MAX = 65535

# Message ids a GCS can stream with SET_MESSAGE_INTERVAL, and the rate "interval 0" means.
STREAM_DEFAULT_HZ: dict[int, float] = {
    1: 2.0,  # SYS_STATUS
    24: 5.0,  # GPS_RAW_INT
    30: 10.0,  # ATTITUDE
    32: 10.0,  # LOCAL_POSITION_NED
    33: 10.0,  # GLOBAL_POSITION_INT
    147: 1.0,  # BATTERY_STATUS
    193: 2.0,  # EKF_STATUS_REPORT
    242: 0.5,  # HOME_POSITION
    245: 2.0,  # EXTENDED_SYS_STATE
}


class Battery:
    """Linear discharge: hover current while armed, nothing while disarmed."""

    __slots__ = ("consumed_mah",)

    def __init__(self) -> None:
        self.consumed_mah = 0.0

    def drain(self, dt: float, armed: bool) -> None:
        if armed:
            self.consumed_mah += BATTERY_HOVER_CURRENT_A * 1000.0 * dt / 3600.0

    @property
    def remaining(self) -> float:
        return max(0.0, 1.0 - self.consumed_mah / BATTERY_CAPACITY_MAH)

    @property
    def cell_voltage(self) -> float:
        return CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * self.remaining


class StreamScheduler:
    """Per message id: period and next due time (simulated seconds)."""

    def __init__(self) -> None:
        self._streams: dict[int, list[float]] = {}

    def set_rate(self, msgid: int, hz: float, now: float) -> None:
        if hz <= 0.0:
            self._streams.pop(msgid, None)
            return
        period = 1.0 / hz
        entry = self._streams.get(msgid)
        if entry is None:
            self._streams[msgid] = [period, now]
        else:
            entry[0] = period
            entry[1] = min(entry[1], now + period)

    def interval_us(self, msgid: int) -> int:
        """MESSAGE_INTERVAL semantics: -1 when not streamed."""
        entry = self._streams.get(msgid)
        return -1 if entry is None else round(entry[0] * 1e6)

    def due(self, now: float) -> list[int]:
        out = []
        for msgid, entry in self._streams.items():
            if now >= entry[1]:
                out.append(msgid)
                # Keep the phase, so a late tick is made up by the next one (at most one message
                # per stream per tick: no bursts); only when more than a whole period behind
                # (a stall) skip the missed periods.
                entry[1] += entry[0]
                if entry[1] <= now - entry[0]:
                    entry[1] = now + entry[0]
        return out


class TelemetrySource(Protocol):
    """What telemetry reads of a vehicle (:class:`sim_sitl_stub.vehicle.StubVehicle` is one):
    named here so that telemetry does not import the vehicle that owns it."""

    sysid: int
    home: tuple[float, float, float]
    start_time: float
    mav: mavlink.MAVLink
    autopilot: Autopilot
    pm: PointMass
    noise: PositionNoise
    velocity_noise: VelocityNoise
    battery: Battery


class Telemetry:
    """Builds the messages of one vehicle from its state."""

    def __init__(self, vehicle: TelemetrySource) -> None:
        self.v = vehicle
        mav = vehicle.mav
        autopilot = vehicle.autopilot.mav_autopilot
        self._hb = mav.heartbeat_encode(MAV_TYPE_QUADROTOR, autopilot, 0, 0, 0)
        self._gpi = mav.global_position_int_encode(0, 0, 0, 0, 0, 0, 0, 0, 0)
        self._lpn = mav.local_position_ned_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._att = mav.attitude_encode(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._ess = mav.extended_sys_state_encode(0, 1)
        self._gps = mav.gps_raw_int_encode(0, 3, 0, 0, 0, 80, 120, 0, 0, 12)
        self._sys = mav.sys_status_encode(
            SENSORS, SENSORS, SENSORS | GEOFENCE, 200, 0, 0, 100, 0, 0, 0, 0, 0, 0
        )
        self._bat = mav.battery_status_encode(0, 0, 1, 32767, [UINT16_MAX] * 10, 0, 0, -1, 100)
        self._ekf = mav.ekf_status_report_encode(EKF_INIT_FLAGS, 0.01, 0.01, 0.01, 0.01, 0.0)
        self.builders: dict[int, Callable[[float], mavlink.MAVLink_message]] = {
            1: self.sys_status,
            24: self.gps_raw_int,
            30: self.attitude,
            32: self.local_position_ned,
            33: self.global_position_int,
            147: self.battery_status,
            193: self.ekf_status_report,
            242: self.home_position,
            245: self.extended_sys_state,
            0: self.heartbeat,
            148: self.autopilot_version,
        }
        self._noise_time = -1.0
        self._noise = (0.0, 0.0, 0.0)

    def available(self, msgid: int, t: float) -> bool:
        """Whether the autopilot has this message to stream yet (no local position before an
        EKF origin, no home before it is set)."""
        if msgid == 32:
            return self.v.autopilot.has_origin(t)
        if msgid == 242:
            return self.v.autopilot.has_home(t)
        return True

    def _boot_ms(self, t: float) -> int:
        return int((t - self.v.start_time) * 1000.0) & 0xFFFFFFFF

    def reported_position(self, t: float) -> tuple[float, float, float]:
        """True position plus this instant's noise sample (one sample shared by all messages)."""
        if t != self._noise_time:
            self._noise_time = t
            self._noise = self.v.noise.sample()
        p, n = self.v.pm.p, self._noise
        return p[0] + n[0], p[1] + n[1], p[2] + n[2]

    def reported_velocity(self, t: float) -> tuple[float, float, float]:
        """True velocity plus the estimator's error at ``t`` (PX4 response model; else exact)."""
        v, n = self.v.pm.v, self.v.velocity_noise.sample(t)
        return v[0] + n[0], v[1] + n[1], v[2] + n[2]

    def heartbeat(self, t: float) -> mavlink.MAVLink_message:
        ap, hb = self.v.autopilot, self._hb
        hb.base_mode = BASE_CUSTOM_MODE_ENABLED | (BASE_SAFETY_ARMED if ap.armed else 0)
        hb.custom_mode = ap.custom_mode
        hb.system_status = MAV_STATE_ACTIVE if ap.armed else MAV_STATE_STANDBY
        return hb

    def global_position_int(self, t: float) -> mavlink.MAVLink_message:
        x, y, z = self.reported_position(t)
        lat, lon, alt = ned_to_geodetic(self.v.home, x, y, z)
        v, m = self.reported_velocity(t), self._gpi
        m.time_boot_ms = self._boot_ms(t)
        m.lat, m.lon = round(lat * 1e7), round(lon * 1e7)
        m.alt, m.relative_alt = round(alt * 1000.0), round(-z * 1000.0)
        m.vx, m.vy, m.vz = (max(-32767, min(32767, round(c * 100.0))) for c in v)
        m.hdg = 0
        return m

    def local_position_ned(self, t: float) -> mavlink.MAVLink_message:
        x, y, z = self.reported_position(t)
        v, m = self.reported_velocity(t), self._lpn
        m.time_boot_ms = self._boot_ms(t)
        m.x, m.y, m.z = x, y, z
        m.vx, m.vy, m.vz = v
        return m

    def attitude(self, t: float) -> mavlink.MAVLink_message:
        # A multicopter tilts to produce horizontal acceleration; yaw is held north.
        a, m = self.v.pm.thrust, self._att
        m.time_boot_ms = self._boot_ms(t)
        m.pitch = -math.atan2(a[0], 9.80665)
        m.roll = math.atan2(a[1], 9.80665)
        m.yaw = 0.0
        return m

    def extended_sys_state(self, t: float) -> mavlink.MAVLink_message:
        self._ess.landed_state = self.v.autopilot.landed_state
        return self._ess

    def gps_raw_int(self, t: float) -> mavlink.MAVLink_message:
        x, y, z = self.reported_position(t)
        lat, lon, alt = ned_to_geodetic(self.v.home, x, y, z)
        v, m = self.v.pm.v, self._gps
        m.time_usec = int((t - self.v.start_time) * 1e6)
        m.lat, m.lon, m.alt = round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0)
        ground = math.hypot(v[0], v[1])
        m.vel = min(UINT16_MAX - 1, round(ground * 100.0))
        m.cog = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100.0) % 36000
        return m

    def sys_status(self, t: float) -> mavlink.MAVLink_message:
        bat, m = self.v.battery, self._sys
        health = SENSORS | GEOFENCE | (PREARM_CHECK if self.v.autopilot.is_ready(t) else 0)
        m.onboard_control_sensors_present = SENSORS | PREARM_CHECK
        m.onboard_control_sensors_enabled = SENSORS | PREARM_CHECK
        m.onboard_control_sensors_health = health
        m.voltage_battery = round(bat.cell_voltage * BATTERY_CELLS * 1000.0)
        m.current_battery = round(BATTERY_HOVER_CURRENT_A * 100) if self.v.autopilot.armed else 50
        m.battery_remaining = round(bat.remaining * 100.0)
        return m

    def battery_status(self, t: float) -> mavlink.MAVLink_message:
        bat, m = self.v.battery, self._bat
        cell_mv = round(bat.cell_voltage * 1000.0)
        m.voltages = [cell_mv] * BATTERY_CELLS + [UINT16_MAX] * (10 - BATTERY_CELLS)
        m.current_battery = round(BATTERY_HOVER_CURRENT_A * 100) if self.v.autopilot.armed else 50
        m.current_consumed = round(bat.consumed_mah)
        m.battery_remaining = round(bat.remaining * 100.0)
        return m

    def ekf_status_report(self, t: float) -> mavlink.MAVLink_message:
        self._ekf.flags = EKF_OK_FLAGS if self.v.autopilot.is_ready(t) else EKF_INIT_FLAGS
        return self._ekf

    def home_position(self, t: float) -> mavlink.MAVLink_message:
        # Asked for before home is set: zeros, which a GCS reads as "no home yet".
        lat, lon, alt = self.v.home if self.v.autopilot.has_home(t) else (0.0, 0.0, 0.0)
        return self.v.mav.home_position_encode(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int((t - self.v.start_time) * 1e6),
        )

    def autopilot_version(self, t: float) -> mavlink.MAVLink_message:
        ap = self.v.autopilot
        major, minor, patch = FLIGHT_SW_VERSION[ap.name]
        encoding = (
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            if ap.param_encoding == "bytewise"
            else mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        )
        version = major << 24 | minor << 16 | patch << 8 | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
        uid = 0x5354_5542_0000_0000 | self.v.sysid  # "STUB" + system id: unique per vehicle
        return self.v.mav.autopilot_version_encode(
            CAPABILITIES | encoding, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid
        )

    def statustext(self, severity: int, text: str) -> mavlink.MAVLink_message:
        return self.v.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50])
