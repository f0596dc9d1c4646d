"""The vehicle model: a live :class:`VehicleRecord` updated from messages (no I/O), and the
immutable :class:`VehicleState` copies handed to callers.

Inbound messages go through a table of ``_handle_<MESSAGE>`` methods keyed by message id; each
may return events (mode or armed changes, status texts) for the bridge to publish.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, cast

from .autopilot import Autopilot
from .clock import MONOTONIC, Clock, ClockSync
from .codec import MSG_ID
from .events import EventKind
from .frames import LocalTangentPlane
from .plausibility import PlausibilityGate
from .types import (
    Attitude,
    BatteryStatus,
    ExtendedSysState,
    GlobalPositionInt,
    Heartbeat,
    HomePosition,
    JSONObject,
    LocalPositionNed,
    Message,
    Statustext,
    SysStatus,
    Timesync,
)

Events = list[tuple[EventKind, JSONObject]]   # what one message changed, for the bridge to publish
LandedState = Literal["unknown", "on_ground", "in_air", "takeoff", "landing"]
# MAV_LANDED_STATE 0..4
LANDED_STATES: tuple[LandedState, ...] = ("unknown", "on_ground", "in_air", "takeoff", "landing")
MAV_MODE_FLAG_SAFETY_ARMED = 128
SETPOINT_WINDOW_S = 1.0
TIMESYNC_PENDING = 8   # requests whose reply we still accept (older ones count as foreign)
# The local origin is estimated only from a global and a local fix sampled at most this far
# apart (autopilot boot time): the local fix is moved to the global one's time with its
# velocity, and over longer gaps acceleration makes that extrapolation worse than the noise.
OFFSET_FIX_WINDOW_S = 0.2
# Low-pass gain of that estimate per fix pair: GPS-derived and local fixes each carry their own
# noise (decimetres); 0.2 averages over ~5 pairs (0.1 s at 50 Hz) yet follows an EKF reset fast.
OFFSET_GAIN = 0.2


@dataclass(frozen=True)
class VehicleState:
    """An immutable copy of what the bridge knows about one vehicle (fleet NED, SI units)."""

    sysid: int
    autopilot: Literal["px4", "ardupilot", "unknown"]
    mode: str
    custom_mode: int
    armed: bool
    landed_state: LandedState
    position: tuple[float, float, float] | None     # fleet NED, from GLOBAL_POSITION_INT
    velocity: tuple[float, float, float] | None     # NED, m/s
    lat: float | None
    lon: float | None
    alt_amsl: float | None
    relative_alt: float | None
    battery_voltage: float | None
    battery_remaining: int | None
    heartbeat_age_s: float
    lost: bool
    last_position_time: float                        # bridge clock (wall s) of the last fix
    link: str
    setpoint_rate_hz: float
    command_rtt_ms: float | None
    packets_in: int
    packets_out: int
    drops: int
    # Additions beyond docs/architecture.md (appended so positional use stays valid):
    local_position: tuple[float, float, float] | None = None   # the vehicle's own LOCAL_NED
    local_velocity: tuple[float, float, float] | None = None
    local_offset: tuple[float, float, float] | None = None      # fleet NED of its LOCAL_NED origin
    home: tuple[float, float, float] | None = None              # lat, lon, alt AMSL
    attitude: tuple[float, float, float] | None = None          # roll, pitch, yaw (rad)
    # Delay awareness, in vehicle time (vehicle seconds: bridge clock * time_scale):
    fix_time: float | None = None          # when ``position`` was sampled (its time_boot_ms)
    fix_age_s: float | None = None         # bridge clock at this snapshot - fix_time
    latency_s: float | None = None         # downlink: arrival - sample time of that fix
    uplink_latency_s: float | None = None  # GCS -> vehicle, TIMESYNC RTT / 2
    clock_offset_s: float | None = None    # bridge clock - vehicle boot clock
    clock_source: str | None = None        # timesync | envelope | None (not known yet)
    # Integrity (issue 8): position/velocity above are the last *trusted* fix while suspect.
    suspect: bool = False            # the latest fixes jumped beyond what the vehicle can fly
    foreign: bool = False            # not in the pinned fleet (--vehicles): never in a mission
    rejected_fixes: int = 0          # GLOBAL_POSITION_INT fixes the plausibility gate refused


class FleetFrame:
    """The fleet origin shared by every vehicle: fixed from config or set by the first vehicle."""

    def __init__(self, origin: tuple[float, float, float] | None = None) -> None:
        self.plane: LocalTangentPlane | None = (
            LocalTangentPlane.from_origin(origin) if origin is not None else None)

    def ensure(self, lat: float, lon: float, alt: float) -> LocalTangentPlane:
        if self.plane is None:
            self.plane = LocalTangentPlane(lat, lon, alt)
        return self.plane


class VehicleRecord:
    """Mutable, live state of one vehicle (system id, component 1) on one link."""

    def __init__(self, sysid: int, link_name: str, frame: FleetFrame,
                 clock: Clock = MONOTONIC, time_scale: float = 1.0) -> None:
        self.sysid = sysid
        self.link_name = link_name
        self.frame = frame
        self.autopilot = Autopilot()
        self.mav_type = 0
        self.mode = "UNKNOWN"
        self.custom_mode = 0
        self.base_mode = 0
        self.armed = False
        self.landed_state: LandedState = "unknown"
        self.lat: float | None = None
        self.lon: float | None = None
        self.alt_amsl: float | None = None
        self.relative_alt: float | None = None
        self.position: tuple[float, float, float] | None = None
        self.velocity: tuple[float, float, float] | None = None
        self.global_boot_ms = 0
        self.local_position: tuple[float, float, float] | None = None
        self.local_velocity: tuple[float, float, float] | None = None
        self.local_boot_ms = 0
        self.local_offset: tuple[float, float, float] | None = None
        self._offset_from_home = False
        self.home: tuple[float, float, float] | None = None
        self.attitude: tuple[float, float, float] | None = None
        self.battery_voltage: float | None = None
        self.battery_remaining: int | None = None
        self.clock = clock               # wall s: heartbeats, fixes, setpoint rates
        self.time_scale = time_scale     # vehicle s per wall s: telemetry stamps, TIMESYNC
        self.last_heartbeat = clock.now()
        self.last_heard = self.last_heartbeat   # any message: a lossy link still shows life
        self.lost = False
        self.last_position_time = 0.0
        self.no_fix_positions = 0   # GLOBAL_POSITION_INT ignored: lat/lon 0/0 or out of range
        self.setpoint_times: deque[float] = deque()
        self.command_rtt_ms: float | None = None
        self.packets_in = 0
        self.packets_out = 0
        self.drops = 0
        self.msg_counts: dict[int, int] = {}
        self.statustexts: deque[tuple[int, str]] = deque(maxlen=50)
        self.clock_sync = ClockSync()
        self.fix_arrival: float | None = None       # vehicle time when ``position`` arrived
        self._timesync_sent: deque[int] = deque(maxlen=TIMESYNC_PENDING)
        self.gate: PlausibilityGate | None = None   # set by the bridge
        self.foreign = False

    def vehicle_time(self) -> float:
        """Now in vehicle seconds (the clock the autopilot's stamps are compared with)."""
        return self.clock.now() * self.time_scale

    # --- snapshot -------------------------------------------------------------------------------
    def setpoint_rate_hz(self, now: float | None = None) -> float:
        now = self.clock.now() if now is None else now
        q = self.setpoint_times
        while q and now - q[0] > SETPOINT_WINDOW_S:
            q.popleft()
        return len(q) / SETPOINT_WINDOW_S

    def note_setpoint(self, now: float) -> None:
        self.setpoint_times.append(now)
        if len(self.setpoint_times) > 1000:  # bounded even if nobody reads the rate
            self.setpoint_rate_hz(now)

    def note_timesync_request(self, ts1_ns: int) -> None:
        """A TIMESYNC request (tc1 = 0) with our clock in ``ts1_ns`` went out."""
        self._timesync_sent.append(ts1_ns)

    def state(self) -> VehicleState:
        now = self.clock.now()
        sync = self.clock_sync.estimate()
        fix_time = fix_age = latency = None
        if self.fix_arrival is not None and sync.offset_s is not None:
            fix_time = self.global_boot_ms * 1e-3 + sync.offset_s
            fix_age = now * self.time_scale - fix_time
            latency = self.fix_arrival - fix_time
        return VehicleState(
            sysid=self.sysid, autopilot=self.autopilot.name, mode=self.mode,
            custom_mode=self.custom_mode, armed=self.armed, landed_state=self.landed_state,
            position=self.position, velocity=self.velocity, lat=self.lat, lon=self.lon,
            alt_amsl=self.alt_amsl, relative_alt=self.relative_alt,
            battery_voltage=self.battery_voltage, battery_remaining=self.battery_remaining,
            heartbeat_age_s=now - self.last_heartbeat, lost=self.lost,
            last_position_time=self.last_position_time, link=self.link_name,
            setpoint_rate_hz=self.setpoint_rate_hz(now), command_rtt_ms=self.command_rtt_ms,
            packets_in=self.packets_in, packets_out=self.packets_out, drops=self.drops,
            local_position=self.local_position, local_velocity=self.local_velocity,
            local_offset=self.local_offset, home=self.home, attitude=self.attitude,
            fix_time=fix_time, fix_age_s=fix_age, latency_s=latency,
            uplink_latency_s=sync.uplink_latency_s, clock_offset_s=sync.offset_s,
            clock_source=sync.source,
            suspect=self.gate.suspect if self.gate is not None else False, foreign=self.foreign,
            rejected_fixes=self.gate.rejected if self.gate is not None else 0)

    def home_alt_amsl(self) -> float | None:
        if self.home is not None:
            return self.home[2]
        if self.alt_amsl is not None and self.relative_alt is not None:
            return self.alt_amsl - self.relative_alt
        return None

    def to_local(self, fleet_ned: tuple[float, float, float]) -> tuple[float, float, float] | None:
        """A fleet-NED point in this vehicle's own LOCAL_NED (None until the offset is known)."""
        o = self.local_offset
        if o is None:
            return None
        return (fleet_ned[0] - o[0], fleet_ned[1] - o[1], fleet_ned[2] - o[2])

    # --- handlers -------------------------------------------------------------------------------
    def handle(self, msgid: int, msg: Message) -> Events:
        """Apply ``msg``; returns (event kind, data) pairs. Unhandled ids are ignored."""
        self.msg_counts[msgid] = self.msg_counts.get(msgid, 0) + 1
        self.last_heard = self.clock.now()
        handler = _HANDLERS.get(msgid)
        if handler is None:
            return []
        return handler(self, msg) or []

    def _handle_HEARTBEAT(self, m: Heartbeat) -> Events:
        events: Events = []
        self.last_heartbeat = self.clock.now()
        if self.autopilot.name == "unknown" or self.mav_type != m.type:
            self.autopilot = Autopilot.from_heartbeat(m.autopilot)
            self.mav_type = m.type
        armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        mode = self.autopilot.mode_name(m.custom_mode, m.base_mode)
        if mode != self.mode:
            events.append(("mode_changed", {"old": self.mode, "new": mode,
                                            "custom_mode": m.custom_mode}))
        if armed != self.armed:
            events.append(("armed_changed", {"armed": armed}))
        self.mode, self.custom_mode, self.base_mode = mode, m.custom_mode, m.base_mode
        self.armed = armed
        return events

    def _handle_GLOBAL_POSITION_INT(self, m: GlobalPositionInt) -> Events:
        if not _valid_fix(m.lat, m.lon):
            # ArduPilot streams zeros before its EKF has an origin: no position, and above all
            # no fleet origin at (0, 0).
            self.no_fix_positions += 1
            return []
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
        plane = self.frame.plane or self.frame.ensure(lat, lon, alt)
        position = plane.to_ned(lat, lon, alt)
        velocity = (m.vx * 0.01, m.vy * 0.01, m.vz * 0.01)
        now = self.clock.now()
        events: Events = []
        if self.gate is not None:
            verdict = self.gate.check(position, velocity, now)
            if verdict.event is not None:
                kind: EventKind = ("position_suspect" if verdict.event == "suspect"
                                   else "position_trusted")
                events.append((kind,
                               {"detail": verdict.detail, "reported": list(position)}))
            if not verdict.trusted:
                return events  # keep the last trusted fix; a forged one is never flown to
        self.lat, self.lon, self.alt_amsl, self.relative_alt = lat, lon, alt, m.relative_alt * 1e-3
        self.position = position
        self.velocity = velocity
        self.global_boot_ms = m.time_boot_ms
        self.last_position_time = now
        self.fix_arrival = self._stamp(m.time_boot_ms)
        return events

    def _stamp(self, time_boot_ms: int) -> float:
        """Feed a telemetry stamp to the clock estimate; returns its arrival time."""
        arrival = self.vehicle_time()
        if self.clock_sync.on_sample(time_boot_ms * 1e-3, arrival):
            self._timesync_sent.clear()
        return arrival

    def _handle_TIMESYNC(self, m: Timesync) -> None:
        if m.tc1 == 0 or m.ts1 not in self._timesync_sent:
            return  # a request from the vehicle, or a reply to another GCS
        self._timesync_sent.remove(m.ts1)
        self.clock_sync.on_timesync(m.ts1 * 1e-9, m.tc1 * 1e-9, self.vehicle_time())

    def _handle_LOCAL_POSITION_NED(self, m: LocalPositionNed) -> None:
        self._stamp(m.time_boot_ms)
        self.local_position = (m.x, m.y, m.z)
        self.local_velocity = (m.vx, m.vy, m.vz)
        self.local_boot_ms = m.time_boot_ms
        if not self._offset_from_home:
            self._estimate_offset()

    def _estimate_offset(self) -> None:
        """Fleet NED of the local origin from the latest global and local fixes (used until a
        HOME_POSITION gives it exactly); the local fix is moved to the global one's time."""
        p, lp, lv = self.position, self.local_position, self.local_velocity
        if p is None or lp is None or lv is None:
            return
        dt = (self.global_boot_ms - self.local_boot_ms) * 1e-3
        if abs(dt) > OFFSET_FIX_WINDOW_S:
            return
        ex = p[0] - (lp[0] + lv[0] * dt)
        ey = p[1] - (lp[1] + lv[1] * dt)
        ez = p[2] - (lp[2] + lv[2] * dt)
        o = self.local_offset
        if o is None:
            self.local_offset = (ex, ey, ez)
        else:
            g = OFFSET_GAIN
            self.local_offset = (o[0] + g * (ex - o[0]), o[1] + g * (ey - o[1]),
                                 o[2] + g * (ez - o[2]))

    def _handle_HOME_POSITION(self, m: HomePosition) -> None:
        if not _valid_fix(m.latitude, m.longitude):
            return  # home not set yet
        lat, lon, alt = m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3
        self.home = (lat, lon, alt)
        plane = self.frame.plane or self.frame.ensure(lat, lon, alt)
        h = plane.to_ned(lat, lon, alt)
        # HOME_POSITION gives home both geodetically and in the local frame: the exact offset.
        self.local_offset = (h[0] - m.x, h[1] - m.y, h[2] - m.z)
        self._offset_from_home = True

    def _handle_EXTENDED_SYS_STATE(self, m: ExtendedSysState) -> None:
        s = m.landed_state
        self.landed_state = LANDED_STATES[s] if 0 <= s < len(LANDED_STATES) else "unknown"

    def _handle_SYS_STATUS(self, m: SysStatus) -> None:
        if m.voltage_battery != 0xFFFF:
            self.battery_voltage = m.voltage_battery * 1e-3
        if m.battery_remaining >= 0:
            self.battery_remaining = int(m.battery_remaining)

    def _handle_BATTERY_STATUS(self, m: BatteryStatus) -> None:
        if m.id != 0:
            return
        cells = [v for v in m.voltages if v != 0xFFFF]
        if cells:
            # The first cell may carry the whole pack voltage (UINT16_MAX - 1 means "use ext").
            self.battery_voltage = sum(cells) * 1e-3
        if m.battery_remaining >= 0:
            self.battery_remaining = int(m.battery_remaining)

    def _handle_ATTITUDE(self, m: Attitude) -> None:
        self._stamp(m.time_boot_ms)
        if math.isfinite(m.roll) and math.isfinite(m.pitch) and math.isfinite(m.yaw):
            self.attitude = (m.roll, m.pitch, m.yaw)

    def _handle_STATUSTEXT(self, m: Statustext) -> Events:
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        self.statustexts.append((m.severity, text))
        return [("statustext", {"severity": m.severity, "text": text})]


def _valid_fix(lat_e7: int, lon_e7: int) -> bool:
    """A usable latitude/longitude (degE7): in range and not the 0/0 sent before a fix."""
    return (-900_000_000 < lat_e7 < 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000
            and (lat_e7, lon_e7) != (0, 0))


# Each handler takes the message type its name says; the table is keyed by that message's id, so
# a handler only ever sees its own type (hence the cast to the common signature).
_Handler = Callable[[VehicleRecord, Message], Events | None]
_HANDLERS: dict[int, _Handler] = {
    MSG_ID[name[len("_handle_"):]]: cast(_Handler, fn)
    for name, fn in vars(VehicleRecord).items() if name.startswith("_handle_")
}
HANDLED_IDS = frozenset(_HANDLERS)
