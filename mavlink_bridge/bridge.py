"""The bridge facade: links from URLs, the fleet's vehicles in one NED frame, commands,
setpoints, GCS heartbeats, link-loss events and .tlog recording.

Every task the bridge starts is in one TaskSupervisor, cancelled and awaited by :meth:`Bridge.stop`;
every socket is closed there too. Nothing here blocks the event loop.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Coroutine, Iterable, Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import cast

from .admission import REPLAY_POLICY_HEARTBEATS, Admission, AdmissionPolicy
from .autopilot import CommandSpec
from .clock import MONOTONIC, Clock
from .codec import MSG_ID, Encoder
from .commands import CommandOutcome, CommandSender
from .config import BridgeConfig, BridgeStats
from .errors import BridgeError, UnknownVehicleError
from .events import BridgeEvent, EventBus, EventKind
from .link import Link, sum_stats
from .messages import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    acceleration_setpoint,
    arm_params,
    gcs_heartbeat,
    position_setpoint,
    request_message_params,
    set_message_interval_params,
    timesync_request,
)
from .plausibility import PlausibilityGate
from .replay import ReplayTransport
from .tasks import TaskSupervisor
from .tlog import TlogWriter
from .transport import TransportOptions
from .types import Address, CommandAck, Heartbeat, JSONValue, Message
from .vehicle import HANDLED_IDS, FleetFrame, VehicleRecord, VehicleState

log = logging.getLogger(__name__)
HEARTBEAT_ID = MSG_ID["HEARTBEAT"]
COMMAND_ACK_ID = MSG_ID["COMMAND_ACK"]
POSITION_ID = MSG_ID["GLOBAL_POSITION_INT"]
AUTOPILOT_COMPONENT = 1
GCS_HEARTBEAT_PERIOD_S = 1.0   # MAVLink's 1 Hz GCS heartbeat
HOUSEKEEPING_HZ = 10.0
RATE_CHECK_S = 5.0
MAX_RATE_REREQUESTS = 5
MAX_DUPLICATE_WARNINGS = 1024
# A vehicle sending positions below this fraction of the requested rate did not take the
# SET_MESSAGE_INTERVAL (lost on a lossy link, or an autopilot that booted after it): ask again.
# Half leaves room for the ordinary loss of a radio link, which must not trigger a re-request.
REREQUEST_BELOW_FRACTION = 0.5
# PX4 engages OFFBOARD only on a live setpoint stream, and its docs ask for more than this before
# switching (PROTOCOL.md): a refused set_offboard at or below it names the rate, not just "denied".
PX4_OFFBOARD_MIN_SETPOINT_HZ = 2.0
OPS = ("arm", "disarm", "set_offboard", "hold", "takeoff", "land")


def _identity(heartbeat: Message) -> tuple[int, int]:
    """(MAV_TYPE, MAV_AUTOPILOT) of a HEARTBEAT: what kind of vehicle it says it is."""
    hb = cast(Heartbeat, heartbeat)
    return hb.type, hb.autopilot


class _LiveVehicles(Mapping[int, VehicleState]):
    """``Bridge.vehicles``: looked up live; each access returns a fresh immutable state."""

    def __init__(self, records: dict[int, VehicleRecord]) -> None:
        self._records = records

    def __getitem__(self, sysid: int) -> VehicleState:
        return self._records[sysid].state()

    def __iter__(self) -> Iterator[int]:
        return iter(sorted(self._records))

    def __len__(self) -> int:
        return len(self._records)


class Bridge:
    """The ground side of the fleet's MAVLink traffic. Use ``async with Bridge(config) as b:``."""

    def __init__(self, config: BridgeConfig, clock: Clock = MONOTONIC) -> None:
        self.config = config
        # Every wait and every reading of the time goes through this one clock (tests pass a
        # ManualClock). Telemetry stamps, TIMESYNC and admission are in the vehicles' time: with
        # sped-up stubs that runs time_scale times faster than this wall clock.
        self.clock = clock
        self._frame = FleetFrame(config.origin)
        self._records: dict[int, VehicleRecord] = {}
        self._addr: dict[int, tuple[Link, Address]] = {}
        self.vehicles: Mapping[int, VehicleState] = _LiveVehicles(self._records)
        self._bus = EventBus()
        self._tasks = TaskSupervisor("bridge")
        self._listeners: list[Callable[[int, int, Message], None]] = []
        self._dup_seen: set[tuple[int, str, Address]] = set()
        self._error_events: set[tuple[str, str]] = set()
        self._t0 = clock.now()
        self._tlog: TlogWriter | None = None
        self._started = False
        self._rate_seen: dict[int, tuple[float, int, int]] = {}  # sysid -> (t, count, rerequests)
        self.admission = Admission(config.admission)
        self._replay_policy = AdmissionPolicy(REPLAY_POLICY_HEARTBEATS, 0.0)
        self.inconsistent_heartbeats = 0
        self._identity: dict[int, tuple[int, int]] = {}   # sysid -> (mav_type, autopilot)
        self._commands = CommandSender(self._transmit, timeout_s=config.command_timeout_s,
                                       retries=config.command_retries,
                                       gcs_system_id=config.gcs_system_id,
                                       gcs_component_id=config.gcs_component_id,
                                       clock=clock)
        wanted = HANDLED_IDS | {COMMAND_ACK_ID}
        self.links: list[Link] = []
        for i, url in enumerate(config.parsed_links):
            enc = Encoder(config.gcs_system_id, config.gcs_component_id,
                          signing_key=config.signing_key, link_id=i)
            opts = TransportOptions(gcs_system_id=config.gcs_system_id)
            link = Link(url, encoder=enc, on_frame=self._on_frame, on_error=self._on_link_error,
                        on_gap=self._on_gap, wanted=wanted, signing_key=config.signing_key,
                        transport_options=opts)
            self.links.append(link)

    def _policy(self, link: Link) -> AdmissionPolicy | None:
        return self._replay_policy if isinstance(link.transport, ReplayTransport) else None

    def _admission_time(self, link: Link) -> float:
        """Vehicle seconds for admission: the recording's own time on a replay link."""
        if isinstance(link.transport, ReplayTransport):
            return link.transport.position_s
        return self.vehicle_time()

    def vehicle_time(self) -> float:
        """Now in vehicle seconds: the bridge clock times ``config.time_scale``."""
        return self.clock.now() * self.config.time_scale

    # --- lifecycle ------------------------------------------------------------------------------
    async def __aenter__(self) -> Bridge:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def start(self) -> None:
        if self._started:
            raise BridgeError("bridge already started")
        self._started = True
        opened: list[Link] = []
        try:
            for link in self.links:
                await link.start()
                opened.append(link)
            # Only once every link is open: a failed start (port in use) leaves no empty .tlog.
            if self.config.tlog_path is not None:
                self._tlog = TlogWriter(self.config.tlog_path, clock=self.clock)
        except BaseException:
            for link in opened:
                await link.stop()
            self._started = False
            raise
        self._spawn(self._heartbeat_loop(), "gcs heartbeat")
        self._spawn(self._housekeeping_loop(), "housekeeping")
        if self.config.timesync_hz > 0:
            self._spawn(self._timesync_loop(), "timesync")

    async def stop(self) -> None:
        await self._tasks.close()
        for link in self.links:
            await link.stop()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self._started = False

    def _spawn(self, coro: Coroutine[object, object, None], name: str) -> asyncio.Task[None]:
        return self._tasks.spawn(coro, name)

    # --- queries --------------------------------------------------------------------------------
    def snapshot(self) -> dict[int, VehicleState]:
        return {s: r.state() for s, r in sorted(self._records.items())}

    def subscribe(self, maxsize: int = 1000) -> asyncio.Queue[BridgeEvent]:
        return self._bus.subscribe(maxsize)

    def unsubscribe(self, queue: asyncio.Queue[BridgeEvent]) -> None:
        self._bus.unsubscribe(queue)

    def add_listener(self, callback: Callable[[int, int, Message], None]) -> Callable[[], None]:
        """Call ``callback(sysid, msgid, msg)`` after each decoded vehicle message updated the
        state (recording, benchmarks); returns a function that removes it."""
        self._listeners.append(callback)
        return lambda: self._listeners.remove(callback) if callback in self._listeners else None

    @property
    def origin(self) -> tuple[float, float, float] | None:
        return self._frame.plane.origin if self._frame.plane is not None else None

    @property
    def replay(self) -> ReplayTransport | None:
        """The first replay link's player (pause/resume/seek/set_speed), if any."""
        for link in self.links:
            if isinstance(link.transport, ReplayTransport):
                return link.transport
        return None

    async def wait_for_vehicles(self, n: int, timeout_s: float) -> list[int]:
        """Wait until ``n`` vehicles have sent a heartbeat and a position; returns their sysids
        (sorted). On timeout returns those that did — check the length."""
        deadline = self.clock.now() + timeout_s
        while True:
            ready = sorted(s for s, r in self._records.items() if r.position is not None)
            if len(ready) >= n or self.clock.now() >= deadline:
                return ready
            await self.clock.sleep(0.05)

    def tlog_snapshot(self) -> tuple[Path, int] | None:
        """(path, size) of the .tlog being written, flushed up to a record boundary."""
        if self._tlog is None:
            return None
        return self._tlog.path, self._tlog.snapshot()

    def stats(self) -> BridgeStats:
        rows = [link.stats() for link in self.links]
        return BridgeStats(links={s.name: s for s in rows}, total=sum_stats(rows),
                           events_dropped=sum(self._bus.dropped.values()),
                           tlog_records=self._tlog.records if self._tlog else 0,
                           unadmitted_frames=self.admission.frames,
                           sources=self.admission.sources(),
                           candidates=tuple(self.admission.candidates()),
                           inconsistent_heartbeats=self.inconsistent_heartbeats)

    # --- inbound --------------------------------------------------------------------------------
    def _on_gap(self, link: Link, addr: Address, sysid: int, compid: int, gap: int) -> bool:
        rec = self._records.get(sysid)
        if rec is None or self._addr[sysid] != (link, addr):
            return False  # not a fleet vehicle's stream: no drops of anyone
        if compid == AUTOPILOT_COMPONENT:
            rec.drops += gap
        return True

    def _publish(self, event_kind: EventKind, sysid: int | None, **data: JSONValue) -> None:
        self._bus.publish(BridgeEvent(event_kind, sysid, data, t=self.clock.now()))

    def _on_link_error(self, link: Link, kind: str, detail: str) -> None:
        if (link.name, kind) not in self._error_events:  # one event per kind per link
            self._error_events.add((link.name, kind))
            self._publish("packet_error", None, link=link.name, kind=kind, detail=detail)

    def _on_frame(self, link: Link, addr: Address, msgid: int, sysid: int, compid: int,
                  raw: bytes, msg: Message | None) -> None:
        if self._tlog is not None:
            self._tlog.write(raw, time.time())
        if sysid == self.config.gcs_system_id:
            return
        rec = self._records.get(sysid)
        if rec is None:
            self._admit(link, addr, msgid, sysid, compid, msg)
            return
        if compid != AUTOPILOT_COMPONENT:
            return
        owner_link, owner_addr = self._addr[sysid]
        if owner_link is not link or owner_addr != addr:
            if rec.lost and self._takes_over(link, addr, msgid, sysid, compid, msg):
                # The vehicle came back from elsewhere (rebooted: new port): it takes the id over.
                log.warning("vehicle %d now heard on %s %s (was %s %s)", sysid, link.name, addr,
                            owner_link.name, owner_addr)
                self._addr[sysid] = (link, addr)
                rec.link_name = link.name
            else:
                link.duplicate_sysid += 1
                key = (sysid, link.name, addr)
                # One warning per claimant, bounded: spoofed addresses are counted, not listed.
                if key not in self._dup_seen and len(self._dup_seen) < MAX_DUPLICATE_WARNINGS:
                    self._dup_seen.add(key)
                    log.warning("system id %d claimed by %s on %s, already used by %s on %s; "
                                "ignoring the newcomer", sysid, addr, link.name, owner_addr,
                                owner_link.name)
                    self._publish("duplicate_sysid", sysid, link=link.name, address=str(addr),
                                  owner_link=owner_link.name, owner_address=str(owner_addr))
                return
        if msgid == HEARTBEAT_ID and msg is not None and (
                _identity(msg) != self._identity.get(sysid)):
            # A vehicle does not turn into another kind of vehicle mid-flight: a heartbeat that
            # says so is damage or forgery; it must not change the vehicle's mode or autopilot.
            self.inconsistent_heartbeats += 1
            return
        rec.packets_in += 1
        if msg is None:
            return
        if msgid == COMMAND_ACK_ID:
            self._commands.on_ack(sysid, cast(CommandAck, msg))
            return
        for kind, data in rec.handle(msgid, msg):
            self._publish(kind, sysid, **data)
        if msgid == HEARTBEAT_ID and rec.lost:
            rec.lost = False
            self._publish("link_regained", sysid, link=link.name)
        for cb in self._listeners:
            cb(sysid, msgid, msg)

    def _takes_over(self, link: Link, addr: Address, msgid: int, sysid: int, compid: int,
                    msg: Message | None) -> bool:
        """A lost vehicle heard from a new address: it is the same vehicle only if the new
        source passes admission with the same kind of vehicle and autopilot."""
        if msgid != HEARTBEAT_ID or msg is None or (
                _identity(msg) != self._identity.get(sysid)):
            return False
        return self.admission.heartbeat((link.name, addr), sysid, compid, cast(Heartbeat, msg),
                                        self._admission_time(link), self._policy(link))

    def _admit(self, link: Link, addr: Address, msgid: int, sysid: int, compid: int,
               msg: Message | None) -> None:
        """Traffic of a system id that is not a fleet vehicle: counted per source address; a
        vehicle joins after enough consistent heartbeats (admission.py)."""
        source = (link.name, addr)
        if msgid != HEARTBEAT_ID or msg is None:
            self.admission.count(source, sysid)
            return
        if not self.admission.heartbeat(source, sysid, compid, cast(Heartbeat, msg),
                                        self._admission_time(link), self._policy(link)):
            return
        rec = VehicleRecord(sysid, link.name, self._frame, clock=self.clock,
                            time_scale=self.config.time_scale)
        if self.config.plausibility is not None and not isinstance(link.transport,
                                                                   ReplayTransport):
            rec.gate = PlausibilityGate(replace(self.config.plausibility,
                                                time_scale=self.config.time_scale))
        rec.foreign = self.config.vehicles is not None and sysid not in self.config.vehicles
        self._records[sysid] = rec
        self._addr[sysid] = (link, addr)
        self._identity[sysid] = _identity(msg)
        rec.handle(msgid, msg)
        rec.packets_in += 1
        self._publish("vehicle_found", sysid, link=link.name, address=str(addr),
                      autopilot=rec.autopilot.name, foreign=rec.foreign)
        if rec.foreign:
            log.warning("vehicle %d on %s %s is not in the pinned fleet %s: reported as foreign, "
                        "never flown", sysid, link.name, addr, list(self.config.vehicles or ()))
        if not link.transport.read_only:  # a replay link has no one to ask
            self._spawn(self._request_telemetry(sysid), f"telemetry request {sysid}")
        for cb in self._listeners:
            cb(sysid, msgid, msg)

    # --- periodic -------------------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        hb = gcs_heartbeat()
        while True:
            for link in self.links:
                raw, _ = link.broadcast(hb)
                if raw is not None and self._tlog is not None:
                    self._tlog.write(raw, time.time())
            await self.clock.sleep(GCS_HEARTBEAT_PERIOD_S)

    async def _housekeeping_loop(self) -> None:
        period = 1.0 / HOUSEKEEPING_HZ
        last_rate_check = self.clock.now()
        while True:
            await self.clock.sleep(period)
            now = self.clock.now()
            timeout = self.config.heartbeat_timeout_s
            for sysid, rec in self._records.items():
                if self._replay_finished(sysid):
                    continue  # the recording ended: silence is its end, not a lost vehicle
                # Lost only when nothing at all is heard: on a 20 % lossy link three 1 Hz
                # heartbeats in a row go missing every few minutes while positions stream on.
                if not rec.lost and now - max(rec.last_heartbeat, rec.last_heard) > timeout:
                    rec.lost = True
                    log.warning("vehicle %d lost: nothing heard for %.1f s", sysid,
                                now - rec.last_heard)
                    self._publish("link_lost", sysid, heartbeat_age_s=now - rec.last_heartbeat,
                                  link=rec.link_name)
            if self._tlog is not None:
                self._tlog.flush_if_due()
            if now - last_rate_check >= RATE_CHECK_S:
                last_rate_check = now
                self._check_rates(now)

    async def _timesync_loop(self) -> None:
        """TIMESYNC requests to every vehicle: their round trips give the uplink latency and
        the clock offset (mavlink_bridge.clock)."""
        period = 1.0 / self.config.timesync_hz
        while True:
            await self.clock.sleep(period)
            for rec in list(self._records.values()):
                if rec.lost:
                    continue
                ts1 = int(self.vehicle_time() * 1e9)
                if self._send(rec, timesync_request(ts1)):
                    rec.note_timesync_request(ts1)

    def _replay_finished(self, sysid: int) -> bool:
        link = self._addr[sysid][0]
        return isinstance(link.transport, ReplayTransport) and (
            link.transport.finished.is_set() or link.transport.paused)

    def _check_rates(self, now: float) -> None:
        """Ask again for telemetry if a vehicle sends positions far below the requested rate."""
        want = self.config.telemetry_rate_hz
        for sysid, rec in self._records.items():
            count = rec.msg_counts.get(POSITION_ID, 0)
            t_prev, c_prev, n_re = self._rate_seen.get(sysid, (now, count, 0))
            self._rate_seen[sysid] = (now, count, n_re)
            read_only = self._addr[sysid][0].transport.read_only
            if rec.lost or read_only or now - t_prev < RATE_CHECK_S * 0.9:
                continue
            rate = (count - c_prev) / (now - t_prev)
            if rate < REREQUEST_BELOW_FRACTION * want and n_re < MAX_RATE_REREQUESTS:
                log.info("vehicle %d: GLOBAL_POSITION_INT at %.1f Hz, requested %.1f Hz; asking "
                         "again", sysid, rate, want)
                self._rate_seen[sysid] = (now, count, n_re + 1)
                self._spawn(self._request_telemetry(sysid), f"telemetry re-request {sysid}")

    def telemetry_plan(self) -> list[tuple[str, float]]:
        """(message name, rate Hz) requested from every vehicle."""
        r = self.config.telemetry_rate_hz
        return [("GLOBAL_POSITION_INT", r), ("LOCAL_POSITION_NED", r),
                ("EXTENDED_SYS_STATE", min(r, 5.0)), ("SYS_STATUS", min(r, 1.0)),
                ("ATTITUDE", min(r, 10.0)), ("HOME_POSITION", 0.2)]

    async def _request_telemetry(self, sysid: int) -> None:
        for name, rate in self.telemetry_plan():
            out = await self._commands.send(sysid, f"set_message_interval {name}",
                                            MAV_CMD_SET_MESSAGE_INTERVAL,
                                            set_message_interval_params(MSG_ID[name], rate))
            if not out.ok:
                log.info("vehicle %d: %s: %s", sysid, out.command, out.detail)
        out = await self._commands.send(sysid, "request_message HOME_POSITION",
                                        MAV_CMD_REQUEST_MESSAGE,
                                        request_message_params(MSG_ID["HOME_POSITION"]))
        if not out.ok:
            log.info("vehicle %d: %s: %s", sysid, out.command, out.detail)

    # --- outbound -------------------------------------------------------------------------------
    def _record(self, sysid: int) -> VehicleRecord:
        rec = self._records.get(sysid)
        if rec is None:
            known = ", ".join(map(str, sorted(self._records))) or "none"
            raise UnknownVehicleError(f"no vehicle with system id {sysid} (known: {known})")
        return rec

    def _send(self, rec: VehicleRecord, msg: Message) -> bool:
        link, addr = self._addr[rec.sysid]
        raw = link.send(msg, addr)
        if raw is None:
            return False
        rec.packets_out += 1
        if self._tlog is not None:
            self._tlog.write(raw, time.time())
        return True

    def _transmit(self, sysid: int, msg: Message) -> bool:
        rec = self._records.get(sysid)
        return rec is not None and self._send(rec, msg)

    def time_boot_ms(self) -> int:
        """Milliseconds since the bridge was created (the GCS's "boot" for setpoint stamps)."""
        return int((self.clock.now() - self._t0) * 1000.0)

    def send_acceleration(self, sysid: int, accel_ned: Sequence[float]) -> None:
        """Send an acceleration setpoint now (type_mask 3135, MAV_FRAME_LOCAL_NED). NED needs no
        translation between frames. Raises ValueError for non-finite input (nothing is sent)."""
        msg = acceleration_setpoint(sysid, self.time_boot_ms(), accel_ned)
        rec = self._record(sysid)
        if self._send(rec, msg):
            rec.note_setpoint(self.clock.now())

    def send_position_hold(self, sysid: int, position_common_ned: Sequence[float]) -> None:
        """Send a position setpoint (type_mask 3576) for a fleet-NED point, converted to the
        vehicle's own LOCAL_NED; a keep-alive for a vehicle the controller is not driving."""
        p = tuple(float(v) for v in position_common_ned)
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError("position_common_ned must be 3 finite numbers, got "
                             f"{position_common_ned!r}")
        rec = self._record(sysid)
        local = rec.to_local((p[0], p[1], p[2]))
        if local is None:
            raise BridgeError(f"vehicle {sysid}: offset between its local frame and the fleet "
                              "frame not known yet (no HOME_POSITION / LOCAL_POSITION_NED)")
        if self._send(rec, position_setpoint(sysid, self.time_boot_ms(), local)):
            rec.note_setpoint(self.clock.now())

    # --- commands -------------------------------------------------------------------------------
    async def command(self, sysid: int, spec: CommandSpec) -> CommandOutcome:
        """Send one command to one vehicle; the outcome says what happened (never raises)."""
        rec = self._records.get(sysid)
        if rec is None:
            return CommandOutcome(sysid, spec.name, False, None,
                                  f"no vehicle with system id {sysid}", 0, None)
        out = await self._commands.send(sysid, spec.name, spec.command, spec.params)
        if out.ok and out.rtt_ms is not None:
            rec.command_rtt_ms = out.rtt_ms
        if not out.ok:
            self._publish("command_failed", sysid, command=out.command, detail=out.detail,
                          result=out.result)
        return out

    def _spec_or_outcome(self, sysid: int, name: str,
                         build: Callable[[VehicleRecord], CommandSpec],
                         ) -> CommandSpec | CommandOutcome:
        rec = self._records.get(sysid)
        if rec is None:
            return CommandOutcome(sysid, name, False, None, f"no vehicle with system id {sysid}",
                                  0, None)
        try:
            return build(rec)
        except (NotImplementedError, ValueError) as exc:
            return CommandOutcome(sysid, name, False, None, str(exc), 0, None)

    async def _run(self, sysid: int, name: str,
                   build: Callable[[VehicleRecord], CommandSpec]) -> CommandOutcome:
        spec = self._spec_or_outcome(sysid, name, build)
        if isinstance(spec, CommandOutcome):
            self._publish("command_failed", sysid, command=name, detail=spec.detail, result=None)
            return spec
        return await self.command(sysid, spec)

    async def arm(self, sysid: int) -> CommandOutcome:
        return await self._run(sysid, "arm", lambda r: CommandSpec(
            "arm", MAV_CMD_COMPONENT_ARM_DISARM, arm_params(True)))

    async def disarm(self, sysid: int) -> CommandOutcome:
        return await self._run(sysid, "disarm", lambda r: CommandSpec(
            "disarm", MAV_CMD_COMPONENT_ARM_DISARM, arm_params(False)))

    async def set_offboard(self, sysid: int) -> CommandOutcome:
        """OFFBOARD on PX4 (needs a setpoint stream > 2 Hz already running), GUIDED on ArduPilot."""
        out = await self._run(sysid, "set_offboard", lambda r: r.autopilot.offboard())
        rec = self._records.get(sysid)
        if not out.ok and rec is not None and rec.autopilot.name == "px4":
            rate = rec.setpoint_rate_hz()
            if rate <= PX4_OFFBOARD_MIN_SETPOINT_HZ:
                return CommandOutcome(out.sysid, out.command, False, out.result,
                                      f"{out.detail}; PX4 enters OFFBOARD only while setpoints "
                                      f"stream above {PX4_OFFBOARD_MIN_SETPOINT_HZ:g} Hz "
                                      f"(measured {rate:.1f} Hz)",
                                      out.attempts, out.rtt_ms)
        return out

    async def hold(self, sysid: int) -> CommandOutcome:
        return await self._run(sysid, "hold", lambda r: r.autopilot.hold())

    async def takeoff(self, sysid: int, altitude_m: float) -> CommandOutcome:
        """Take off to ``altitude_m`` above home (PX4: converted to AMSL from home)."""
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"altitude_m must be a finite number > 0, got {altitude_m!r}")
        return await self._run(sysid, "takeoff",
                               lambda r: r.autopilot.takeoff(altitude_m, r.home_alt_amsl()))

    async def land(self, sysid: int) -> CommandOutcome:
        return await self._run(sysid, "land", lambda r: r.autopilot.land())

    async def for_all(self, op: str, sysids: Iterable[int] | None = None,
                      **kwargs: float) -> dict[int, CommandOutcome]:
        """Run ``op`` (arm, disarm, set_offboard, hold, takeoff, land) on every vehicle in
        ``sysids`` (None: all known) concurrently; one outcome each, exceptions as outcomes."""
        if op not in OPS:
            raise ValueError(f"unknown fleet operation {op!r}; known: {', '.join(OPS)}")
        ids = sorted(self._records) if sysids is None else list(sysids)
        fn = getattr(self, op)
        results = await asyncio.gather(*(fn(s, **kwargs) for s in ids), return_exceptions=True)
        out: dict[int, CommandOutcome] = {}
        for s, r in zip(ids, results, strict=True):
            if isinstance(r, CommandOutcome):
                out[s] = r
            elif isinstance(r, Exception):
                out[s] = CommandOutcome(s, op, False, None, f"{type(r).__name__}: {r}", 0, None)
            else:
                raise r  # CancelledError / KeyboardInterrupt are not outcomes
        return out
