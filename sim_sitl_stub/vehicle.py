"""One stub vehicle: its UDP socket, MAVLink dispatch, physics stepping and telemetry.

The socket is bound to an ephemeral port and sends to ``destination`` until a datagram arrives;
from then on it answers the source address of the last datagram received, as PX4 SITL does.
The fleet's scheduler loop drives ``advance``/``emit``; inbound datagrams are handled as they
arrive (commands are acknowledged at once, setpoints take effect at the next physics step).
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .ardupilot import ArduCopter
from .config import StubConfig
from .control import Setpoint
from .dynamics import DynamicsParams, PointMass, PositionNoise, VelocityNoise
from .mission import MissionProtocol, home_item
from .params import Param, ParamError
from .personality import ACCEPTED, DENIED, FORCE_MAGIC, UNSUPPORTED, Autopilot
from .px4 import PX4
from .telemetry import STREAM_DEFAULT_HZ, Battery, StreamScheduler, Telemetry

PERSONALITIES: dict[str, type[Autopilot]] = {"px4": PX4, "ardupilot": ArduCopter}
COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1: MAVSDK ignores component 0
SIGNING_EPOCH = 1420070400.0  # MAVLink 2 signing timestamps: 10 µs units since 2015-01-01 UTC
FRAME_LOCAL_NED = 1
SOCKET_RCVBUF = 1 << 20
SETPOINT_LOG_LEN = 4096
"""Setpoints kept in ``StubVehicle.setpoint_log`` (about 4 minutes at 15 Hz)."""

CMD_NAV_RTL, CMD_NAV_LAND, CMD_NAV_TAKEOFF = 20, 21, 22
CMD_DO_SET_MODE, CMD_GET_HOME_POSITION, CMD_ARM_DISARM = 176, 410, 400
CMD_GET_MESSAGE_INTERVAL, CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 510, 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_AUTOPILOT_VERSION, MSG_HOME_POSITION = 148, 242

# REQUEST_DATA_STREAM (deprecated, still what MAVProxy/Mission Planner send to ArduPilot):
# MAV_DATA_STREAM id -> the message ids ArduCopter puts in that group.
DATA_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    2: (1, 24),  # EXTENDED_STATUS: SYS_STATUS, GPS_RAW_INT
    6: (32, 33),  # POSITION: LOCAL_POSITION_NED, GLOBAL_POSITION_INT
    10: (30,),  # EXTRA1: ATTITUDE
    12: (147, 193, 245),  # EXTRA3: BATTERY_STATUS, EKF_STATUS_REPORT, EXTENDED_SYS_STATE
}


@dataclass(frozen=True)
class StubState:
    """True state of a vehicle for tests (local NED about its own home, simulated time)."""

    sysid: int
    autopilot: str  # "px4" | "ardupilot"
    time: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    acceleration: tuple[float, float, float]
    armed: bool
    mode: str
    custom_mode: int
    landed: bool
    landed_state: int


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, vehicle: StubVehicle) -> None:
        self.vehicle = vehicle

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.vehicle.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while no GCS listens yet: expected, keep sending.
        self.vehicle.send_errors += 1


class StubVehicle:
    """A MAVLink vehicle (system ``sysid``, component 1) with one autopilot personality."""

    def __init__(
        self,
        index: int,
        config: StubConfig,
        autopilot: str,
        home: tuple[float, float, float],
        destination: tuple[str, int],
        clock: Any,
    ) -> None:
        if autopilot not in PERSONALITIES:
            raise ValueError(f"autopilot {autopilot!r}: expected one of {tuple(PERSONALITIES)}")
        self.index = index
        self.sysid = index + 1
        self.config = config
        self.home = home
        self.destination = destination
        self.gcs_address: tuple[str, int] = destination
        self._clock = clock
        self.start_time = clock.now
        self.time = clock.now
        self.mav = mavlink.MAVLink(self, srcSystem=self.sysid, srcComponent=COMPONENT_ID)
        self.mav.robust_parsing = True
        if config.signing_key is not None:
            # Sign everything sent; pymavlink's parser then rejects unsigned and wrongly signed
            # frames (they come out as BAD_DATA, which no handler takes).
            signing = self.mav.signing
            signing.secret_key = config.signing_key
            signing.sign_outgoing = True
            signing.timestamp = int((time.time() - SIGNING_EPOCH) * 100_000)
        dt = 1.0 / config.physics_hz
        response = config.response_for(autopilot)
        self.pm = PointMass(
            DynamicsParams(config.tau_s, config.a_max, config.v_max, dt, config.wind_ned),
            response=response,
            seed=config.seed * 1000 + 200 + self.sysid,
        )
        self.noise = PositionNoise(config.position_noise_m, config.seed * 1000 + self.sysid)
        self.velocity_noise = VelocityNoise(
            response.velocity_noise if response is not None else 0.0,
            response.velocity_noise_tau_s if response is not None else 1.0,
            config.seed * 1000 + 300 + self.sysid,
        )
        self._link_rng = random.Random(config.seed * 1000 + 500 + self.sysid)
        self.battery = Battery()
        self.autopilot: Autopilot = PERSONALITIES[autopilot](self, self.start_time)
        self.telemetry = Telemetry(self)
        self.streams = StreamScheduler()
        for msgid, hz in self.autopilot.default_stream_rates().items():
            self.streams.set_rate(msgid, hz, self.start_time)
        self._next_heartbeat = self.start_time
        self._transport: asyncio.DatagramTransport | None = None
        self.running = False
        # A radio out of range: the vehicle flies on, nothing gets through either way.
        self.link_down = False
        self.packets_in = self.packets_out = self.send_errors = self.dropped = 0
        # (physics time from which it acts, setpoint) of each SET_POSITION_TARGET_LOCAL_NED
        # received for this vehicle in MAV_FRAME_LOCAL_NED, whether the autopilot follows it or
        # not: lets tests predict the motion from what arrived, free of delivery jitter.
        self.setpoint_log: deque[tuple[float, Setpoint]] = deque(maxlen=SETPOINT_LOG_LEN)
        self.mission = MissionProtocol(
            self.mav,
            self.send,
            self.statustext,
            # ArduPilot keeps its home as mission item 0; PX4's mission starts with the first item.
            (lambda: home_item(self.home))
            if getattr(self.autopilot, "mission_home_at_seq0", False)
            else None,
        )
        self._handlers = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }
        for name in self.mission.message_types:
            self._handlers[name] = self._on_mission

    # ---- lifecycle ------------------------------------------------------------------------
    async def open(self, bind_host: str) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=(bind_host, 0)
        )
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_RCVBUF)
        self._transport = transport
        self.running = True

    def close(self) -> None:
        self.running = False
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The (host, port) this vehicle's socket is bound to (where a GCS sends to it)."""
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    @property
    def state(self) -> StubState:
        ap, pm = self.autopilot, self.pm
        return StubState(
            self.sysid,
            ap.name,
            self.time,
            (pm.p[0], pm.p[1], pm.p[2]),
            (pm.v[0], pm.v[1], pm.v[2]),
            (pm.a[0], pm.a[1], pm.a[2]),
            ap.armed,
            ap.mode,
            ap.custom_mode,
            pm.landed,
            ap.landed_state,
        )

    # ---- output ---------------------------------------------------------------------------
    def write(self, buf: bytes) -> None:
        """File-like sink for pymavlink's ``MAVLink.send``: loss and latency, then the socket."""
        if self._transport is None:
            return
        if self.link_down or (
            self.config.packet_loss and self._link_rng.random() < self.config.packet_loss
        ):
            self.dropped += 1
            return
        self.packets_out += 1
        if self.config.latency_s:
            delay = self.config.latency_s / self.config.time_scale
            asyncio.get_running_loop().call_later(delay, self._sendto, bytes(buf), self.gcs_address)
        else:
            self._transport.sendto(buf, self.gcs_address)

    def _sendto(self, buf: bytes, addr: tuple[str, int]) -> None:
        if self._transport is not None:
            self._transport.sendto(buf, addr)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.mav.send(msg)

    def statustext(self, severity: int, text: str) -> None:
        self.send(self.telemetry.statustext(severity, text))

    # ---- simulation -----------------------------------------------------------------------
    def advance(self, until: float) -> None:
        """Step physics and autopilot in fixed steps of 1 / physics_hz up to ``until``."""
        pm, ap = self.pm, self.autopilot
        dt = pm.dt
        steps = math.floor((until - self.time) / dt + 1e-9)
        if steps <= 0:
            return
        self.battery.drain(steps * dt, ap.armed)
        if not ap.armed and pm.on_ground and not any(pm.v) and not any(pm.a):
            # At rest on the ground, disarmed: nothing moves; only timers need the time.
            self.time += steps * dt
            ap.update(self.time)
            return
        t = self.time
        for _ in range(steps):
            ap.update(t)
            own, ext = ap.command_split()
            pm.step(own, ext)
            t += dt
        self.time = t

    def emit(self, now: float) -> None:
        """Send the heartbeat (1 Hz) and every stream that is due at ``now``."""
        if now >= self._next_heartbeat:
            self._next_heartbeat += 1.0
            if self._next_heartbeat <= now:
                self._next_heartbeat = now + 1.0
            self.send(self.telemetry.heartbeat(now))
        if self.mission.upload is not None:
            self.mission.tick(time.monotonic())
        builders = self.telemetry.builders
        for msgid in self.streams.due(now):
            if self.telemetry.available(msgid, now):
                self.send(builders[msgid](now))

    # ---- input ----------------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        if not self.running:
            return
        if self.link_down or (
            self.config.packet_loss and self._link_rng.random() < self.config.packet_loss
        ):
            self.dropped += 1
            return
        if self.config.latency_s:
            delay = self.config.latency_s / self.config.time_scale
            asyncio.get_running_loop().call_later(delay, self._ingest, data, addr)
        else:
            self._ingest(data, addr)

    def _ingest(self, data: bytes, addr: tuple[str, int]) -> None:
        if not self.running:
            return
        if self.config.signing_key is None:
            self.gcs_address = addr
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        if self.config.signing_key is not None:
            msgs = [m for m in msgs if m.get_type() != "BAD_DATA"]
            if msgs:  # only a verified sender may take over the replies
                self.gcs_address = addr
        for msg in msgs:
            self.packets_in += 1
            handler = self._handlers.get(msg.get_type())
            if handler is not None:
                handler(msg)

    def _for_me(self, msg: Any) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, COMPONENT_ID)

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self.send(
            self.mav.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_command_long(self, msg: Any) -> None:
        if self._for_me(msg):
            params = (
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                msg.param5,
                msg.param6,
                msg.param7,
            )
            self._command(msg, msg.command, params)

    def _on_command_int(self, msg: Any) -> None:
        if self._for_me(msg):
            params = (
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                msg.x / 1e7,
                msg.y / 1e7,
                msg.z,
            )
            self._command(msg, msg.command, params)

    def _command(self, msg: Any, command: int, p: tuple[float, ...]) -> None:
        t = self._clock.now
        ap = self.autopilot
        after: mavlink.MAVLink_message | None = None
        if command == CMD_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            result = ap.arm(t, force) if p[0] == 1.0 else ap.disarm(t, force)
        elif command == CMD_DO_SET_MODE:
            result = ap.set_mode(p[0], p[1], p[2], t)
        elif command == CMD_NAV_TAKEOFF:
            result = ap.takeoff(p, t)
        elif command == CMD_NAV_LAND:
            result = ap.land(t)
        elif command == CMD_NAV_RTL:
            result = ap.return_to_launch(t)
        elif command == CMD_SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(int(p[0]), p[1], t)
        elif command == CMD_GET_MESSAGE_INTERVAL:
            result = ACCEPTED
            msgid = int(p[0])
            after = self.mav.message_interval_encode(msgid, self.streams.interval_us(msgid))
        elif command == CMD_REQUEST_MESSAGE:
            builder = self.telemetry.builders.get(int(p[0]))
            result = UNSUPPORTED if builder is None else ACCEPTED
            after = None if builder is None else builder(t)
        elif command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = ACCEPTED, self.telemetry.autopilot_version(t)
        elif command == CMD_GET_HOME_POSITION:
            result, after = ACCEPTED, self.telemetry.home_position(t)
        else:
            result = UNSUPPORTED
        self._ack(msg, command, result)
        if after is not None:
            self.send(after)

    def _set_message_interval(self, msgid: int, interval_us: float, t: float) -> int:
        if msgid == 0:
            return ACCEPTED  # the heartbeat stays at 1 Hz
        if msgid not in STREAM_DEFAULT_HZ:
            return DENIED
        if interval_us < 0:
            hz = 0.0
        elif interval_us == 0:
            hz = self.autopilot.default_stream_rates().get(msgid, STREAM_DEFAULT_HZ[msgid])
        else:
            hz = 1e6 / interval_us
        self.streams.set_rate(msgid, hz, t)
        return ACCEPTED

    def _on_request_data_stream(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        groups = (
            DATA_STREAM_GROUPS.values()
            if msg.req_stream_id == 0
            else (DATA_STREAM_GROUPS.get(msg.req_stream_id, ()),)
        )
        hz = float(msg.req_message_rate) if msg.start_stop else 0.0
        for group in groups:
            for msgid in group:
                self.streams.set_rate(msgid, hz, self._clock.now)

    def _on_setpoint(self, msg: Any) -> None:
        if not self._for_me(msg) or msg.coordinate_frame != FRAME_LOCAL_NED:
            return
        sp = Setpoint.from_fields(
            self._clock.now,
            msg.type_mask,
            (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz),
        )
        # Physics has been stepped up to self.time; the next step is the first to use ``sp``.
        self.setpoint_log.append((self.time, sp))
        if not sp.is_empty:
            self.autopilot.on_setpoint(sp, self._clock.now)

    def _param_value(self, param: Param) -> None:
        table = self.autopilot.params
        self.send(
            self.mav.param_value_encode(
                param.name.encode("ascii"),
                table.wire_value(param),
                param.param_type,
                len(table),
                table.index_of(param.name),
            )
        )

    def _on_param_request_list(self, msg: Any) -> None:
        if self._for_me(msg):
            for param in self.autopilot.params:
                self._param_value(param)

    def _on_param_request_read(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        table = self.autopilot.params
        try:
            param = (
                table.by_index(msg.param_index)
                if msg.param_index >= 0
                else table.by_name(msg.param_id)
            )
        except ParamError:
            return  # unknown: silence, like both autopilots
        self._param_value(param)

    def _on_param_set(self, msg: Any) -> None:
        if not self._for_me(msg):
            return
        table = self.autopilot.params
        if msg.param_id not in table:
            return
        try:
            param = table.set_from_wire(msg.param_id, msg.param_value, msg.param_type)
        except ParamError as exc:
            self.statustext(4, str(exc)[:50])
            param = table.by_name(msg.param_id)
        self._param_value(param)

    def _on_mission(self, msg: Any) -> None:
        # Wall time: the handshake's retries pace themselves to the GCS, not to the simulation.
        if self._for_me(msg):
            self.mission.handle(msg, time.monotonic())

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            now_ns = int((self._clock.now - self.start_time) * 1e9)
            self.send(self.mav.timesync_encode(now_ns, msg.ts1))

    def _on_ping(self, msg: Any) -> None:
        if msg.target_system == 0:
            self.send(
                self.mav.ping_encode(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )
