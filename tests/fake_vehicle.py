"""A pymavlink-scripted fake vehicle for the bridge's unit tests (not a test module itself).

It speaks plain pymavlink (its own parser and encoder, not the bridge's codec), so the tests
check the bridge against an independent MAVLink implementation.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink


class _Sink:
    def __init__(self) -> None:
        self.out: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.out.append(bytes(buf))


@dataclass
class CommandScript:
    """How the fake answers COMMAND_LONG ``command``: ignore the first ``drop`` copies, then send
    ``in_progress`` IN_PROGRESS acks (``progress_gap_s`` apart) before ``result``."""

    drop: int = 0
    in_progress: int = 0
    progress_gap_s: float = 0.3
    result: int = mavlink.MAV_RESULT_ACCEPTED
    seen: list[Any] = field(default_factory=list)


class FakeVehicle(asyncio.DatagramProtocol):
    def __init__(self, sysid: int, gcs: tuple[str, int], *, autopilot: int = 12,
                 custom_mode: int = 0, signing_key: bytes | None = None) -> None:
        self.sysid = sysid
        self.gcs = gcs
        self.sink = _Sink()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=sysid, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        if signing_key is not None:
            for m in (self.mav, self.rx):
                m.signing.secret_key = signing_key
                m.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            self.mav.signing.sign_outgoing = True
        self.autopilot = autopilot
        self.custom_mode = custom_mode
        self.base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.scripts: dict[int, CommandScript] = {}
        self.received: list[Any] = []
        self.received_at: list[float] = []  # time.monotonic() of each entry of ``received``
        self.rx_errors = 0
        self.transport: asyncio.DatagramTransport | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self.heartbeats = True

    async def open(self) -> FakeVehicle:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: self, local_addr=("127.0.0.1", 0))
        self._tasks.add(asyncio.create_task(self._heartbeat_loop()))
        return self

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError):
                await t
        if self.transport is not None:
            self.transport.close()

    @property
    def address(self) -> tuple[str, int]:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")

    # --- sending --------------------------------------------------------------------------------
    def send(self, msg: Any) -> bytes:
        self.mav.send(msg)
        raw = self.sink.out.pop()
        assert self.transport is not None
        self.transport.sendto(raw, self.gcs)
        return raw

    def send_raw(self, raw: bytes) -> None:
        assert self.transport is not None
        self.transport.sendto(raw, self.gcs)

    def heartbeat(self) -> bytes:
        return self.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, self.autopilot, self.base_mode, self.custom_mode,
            mavlink.MAV_STATE_ACTIVE, 3))

    def global_position(self, lat: float, lon: float, alt: float, rel: float = 0.0,
                        v: tuple[float, float, float] = (0, 0, 0), t_ms: int = 0) -> bytes:
        return self.send(mavlink.MAVLink_global_position_int_message(
            t_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), round(rel * 1000),
            round(v[0] * 100), round(v[1] * 100), round(v[2] * 100), 0))

    async def _heartbeat_loop(self) -> None:
        while True:
            if self.heartbeats:
                self.heartbeat()
            await asyncio.sleep(0.2)

    # --- receiving ------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            msgs = self.rx.parse_buffer(data) or []
        except mavlink.MAVError:
            self.rx_errors += 1
            return
        now = time.monotonic()
        for m in msgs:
            self.received.append(m)
            self.received_at.append(now)
            if m.get_type() == "COMMAND_LONG" and m.target_system == self.sysid:
                self._on_command(m)

    def _on_command(self, m: Any) -> None:
        script = self.scripts.setdefault(m.command, CommandScript())
        script.seen.append(m)
        if len(script.seen) <= script.drop:
            return
        t = asyncio.get_running_loop().create_task(self._answer(m, script))
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    async def _answer(self, m: Any, script: CommandScript) -> None:
        for _ in range(script.in_progress):
            self.send(mavlink.MAVLink_command_ack_message(m.command, 5, 0, 0, 255, 190))
            await asyncio.sleep(script.progress_gap_s)
        self.send(mavlink.MAVLink_command_ack_message(m.command, script.result, 0, 0, 255, 190))
        if m.command == mavlink.MAV_CMD_DO_SET_MODE and script.result == 0:
            self.custom_mode = int(m.param2) << 16 if self.autopilot == 12 else int(m.param2)
        if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and script.result == 0:
            armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            on = m.param1 == 1
            self.base_mode = (self.base_mode | armed) if on else (self.base_mode & ~armed)

    def of_type(self, name: str) -> list[Any]:
        return [m for m in self.received if m.get_type() == name]

    def arrival_times(self, name: str) -> list[float]:
        return [t for m, t in zip(self.received, self.received_at, strict=True)
                if m.get_type() == name]
