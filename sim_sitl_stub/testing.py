"""A small asyncio-friendly ground station on pymavlink, for tests that fly stub vehicles.

``GcsLink`` listens like ``udpin:127.0.0.1:P`` (vehicles send to it, it answers the sender) and
polls its socket without blocking the event loop that runs the fleet. It is deliberately plain
pymavlink so tests of the stub do not depend on ``mavlink_bridge``.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any, Literal

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from .config import StubConfig
from .fleet import StubFleet, free_udp_base_port

Vec3 = tuple[float, float, float]
POLL_S = 0.002
ACCEL_ONLY_MASK = 3135


class GcsLink:
    """One UDP GCS socket; every message received is kept in ``history`` (wall time, msg)."""

    def __init__(
        self, port: int, host: str = "127.0.0.1", system_id: int = 255, component_id: int = 190
    ) -> None:
        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:{host}:{port}", source_system=system_id, source_component=component_id
        )
        self.history: list[tuple[float, Any]] = []
        self._cursor = 0

    def close(self) -> None:
        self.conn.close()

    def poll(self) -> list[Any]:
        """Read everything waiting on the socket (non-blocking)."""
        out = []
        while True:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            self.history.append((time.monotonic(), msg))
            out.append(msg)
        return out

    def mark(self) -> int:
        """Index into ``history``: ``recv(..., since=mark)`` ignores messages before it."""
        self.poll()
        return len(self.history)

    async def recv(
        self,
        types: str | Iterable[str],
        predicate: Callable[[Any], bool] | None = None,
        timeout_s: float = 3.0,
        since: int | None = None,
        sysid: int | None = None,
    ) -> Any:
        """First ``types`` message (after ``since``) matching ``predicate``, else TimeoutError."""
        wanted = {types} if isinstance(types, str) else set(types)
        index = self.mark() if since is None else since
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            while index < len(self.history):
                msg = self.history[index][1]
                index += 1
                if (
                    msg.get_type() in wanted
                    and (sysid is None or msg.get_srcSystem() == sysid)
                    and (predicate is None or predicate(msg))
                ):
                    return msg
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {sorted(wanted)} within {timeout_s} s")
            await asyncio.sleep(POLL_S)

    async def collect(self, wall_seconds: float) -> list[Any]:
        """Every message received over the next ``wall_seconds``."""
        start = self.mark()
        deadline = time.monotonic() + wall_seconds
        while time.monotonic() < deadline:
            self.poll()
            await asyncio.sleep(POLL_S)
        self.poll()
        return [m for _, m in self.history[start:]]

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID

    async def command(
        self, sysid: int, command: int, *params: float, timeout_s: float = 2.0
    ) -> Any:
        """COMMAND_LONG to (sysid, 1); returns its COMMAND_ACK."""
        p = [*params, *[0.0] * (7 - len(params))]
        since = self.mark()
        self.conn.mav.command_long_send(sysid, 1, command, 0, *p)
        return await self.recv(
            "COMMAND_ACK",
            lambda m: m.command == command,
            timeout_s=timeout_s,
            since=since,
            sysid=sysid,
        )

    def send_accel(self, sysid: int, accel: tuple[float, float, float]) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, sysid, 1, 1, ACCEL_ONLY_MASK, 0, 0, 0, 0, 0, 0, *accel, 0, 0
        )

    def send_setpoint(
        self,
        sysid: int,
        type_mask: int,
        pos: Vec3 = (0.0, 0.0, 0.0),
        vel: Vec3 = (0.0, 0.0, 0.0),
        acc: Vec3 = (0.0, 0.0, 0.0),
    ) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, sysid, 1, 1, type_mask, *pos, *vel, *acc, 0, 0
        )

    def set_message_interval(self, sysid: int, msgid: int, interval_us: float) -> None:
        self.conn.mav.command_long_send(sysid, 1, 511, 0, msgid, interval_us, 0, 0, 0, 0, 0)


@contextlib.asynccontextmanager
async def one_vehicle(
    autopilot: Literal["px4", "ardupilot"], *, ready_after_s: float = 0.0,
    time_scale: float = 1.0, ideal: bool = False
) -> AsyncIterator[tuple[StubFleet, GcsLink]]:
    """One stub vehicle on a free port and a pymavlink GCS that has seen its first heartbeat.

    ``ideal``: the first-order-lag vehicle instead of the autopilot's measured response."""
    port = free_udp_base_port(1)
    gcs = GcsLink(port)
    config = StubConfig(
        autopilot=autopilot, ready_after_s=ready_after_s, time_scale=time_scale, ideal=ideal
    )
    try:
        async with StubFleet(1, config, base_port=port) as fleet:
            await gcs.recv("HEARTBEAT")
            yield fleet, gcs
    finally:
        gcs.close()
