"""COMMAND_LONG / COMMAND_ACK as futures, with timeout, resends and IN_PROGRESS handling.

A command is matched to its ACK by (vehicle system id, command id). Each resend after a timeout
increments ``confirmation`` (MAVLink command protocol); MAV_RESULT_IN_PROGRESS (5) restarts the
wait without using up an attempt. The result is always a :class:`CommandOutcome`, never an
exception, so fleet-wide commands can report one outcome per vehicle.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

from .clock import MONOTONIC, Clock
from .messages import command_long
from .types import CommandAck, Message

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                    4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY",
                    8: "COMMAND_INT_ONLY", 9: "COMMAND_UNSUPPORTED_MAV_FRAME"}
IN_PROGRESS_LIMIT_S = 30.0  # give up on a command that reports progress for longer than this


@dataclass(frozen=True)
class CommandOutcome:
    """What became of one command to one vehicle. ``result`` is the MAV_RESULT (None: no ACK)."""

    sysid: int
    command: str
    ok: bool
    result: int | None
    detail: str
    attempts: int
    rtt_ms: float | None


class _Pending:
    __slots__ = ("acks",)

    def __init__(self) -> None:
        self.acks: asyncio.Queue[CommandAck] = asyncio.Queue()


class CommandSender:
    """Sends commands through ``transmit(sysid, message)`` and resolves them from COMMAND_ACKs."""

    def __init__(self, transmit: Callable[[int, Message], bool], *, timeout_s: float = 0.5,
                 retries: int = 3, gcs_system_id: int = 255, gcs_component_id: int = 190,
                 clock: Clock = MONOTONIC) -> None:
        if timeout_s <= 0 or retries < 0:
            raise ValueError(f"command timeout_s must be > 0 and retries >= 0, got {timeout_s}, "
                             f"{retries}")
        self._transmit = transmit
        self._clock = clock
        self.timeout_s = timeout_s
        self.retries = retries
        self._gcs = (gcs_system_id, gcs_component_id)
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._locks: dict[tuple[int, int], asyncio.Lock] = {}
        self.unmatched_acks = 0

    def on_ack(self, sysid: int, msg: CommandAck) -> bool:
        """Feed a COMMAND_ACK from ``sysid``; returns whether a pending command took it."""
        tgt_sys = getattr(msg, "target_system", 0)   # a MAVLink 1 ACK has no target fields
        if tgt_sys not in (0, self._gcs[0]):
            return False  # an ACK meant for another GCS on the same link
        p = self._pending.get((sysid, msg.command))
        if p is None:
            self.unmatched_acks += 1
            return False
        p.acks.put_nowait(msg)
        return True

    async def send(self, sysid: int, name: str, command: int, params: tuple[float, ...],
                   *, target_component: int = 1, timeout_s: float | None = None,
                   retries: int | None = None) -> CommandOutcome:
        """Send and wait for the ACK, resending up to ``retries`` times. Never raises on failure."""
        key = (sysid, command)
        lock = self._locks.setdefault(key, asyncio.Lock())
        async with lock:  # one outstanding command per (vehicle, command id): ACKs are ambiguous
            return await self._send_locked(sysid, name, command, params, target_component,
                                           self.timeout_s if timeout_s is None else timeout_s,
                                           self.retries if retries is None else retries)

    async def _send_locked(self, sysid: int, name: str, command: int, params: tuple[float, ...],
                           target_component: int, timeout_s: float, retries: int) -> CommandOutcome:
        key = (sysid, command)
        pending = _Pending()
        self._pending[key] = pending
        attempts = 0
        clock = self._clock
        t_first = clock.now()
        in_progress_since: float | None = None
        try:
            while attempts <= retries:
                msg = command_long(sysid, target_component, command, params, confirmation=attempts)
                attempts += 1
                t_sent = clock.now()
                if not self._transmit(sysid, msg):
                    return CommandOutcome(sysid, name, False, None,
                                          "could not send: the vehicle's link has no peer address",
                                          attempts, None)
                deadline = t_sent + timeout_s
                while True:
                    remaining = deadline - clock.now()
                    if remaining <= 0:
                        break
                    ack = await self._next_ack(pending, remaining)
                    if ack is None:
                        break
                    now = clock.now()
                    if ack.result == MAV_RESULT_IN_PROGRESS:
                        in_progress_since = in_progress_since or now
                        if now - in_progress_since > IN_PROGRESS_LIMIT_S:
                            return CommandOutcome(sysid, name, False, ack.result,
                                                  f"still IN_PROGRESS after "
                                                  f"{IN_PROGRESS_LIMIT_S:.0f} s",
                                                  attempts, None)
                        deadline = now + timeout_s  # progress reported: keep waiting
                        continue
                    rtt_ms = (now - t_sent) * 1000.0
                    result_name = MAV_RESULT_NAMES.get(ack.result, str(ack.result))
                    ok = ack.result == MAV_RESULT_ACCEPTED
                    detail = result_name if ok else f"{result_name} (MAV_RESULT {ack.result})"
                    return CommandOutcome(sysid, name, ok, ack.result, detail, attempts, rtt_ms)
                if in_progress_since is not None:
                    # Progress was reported, then silence: resending would restart the action.
                    return CommandOutcome(sysid, name, False, MAV_RESULT_IN_PROGRESS,
                                          f"IN_PROGRESS, then no final ACK within {timeout_s} s",
                                          attempts, None)
            waited = clock.now() - t_first
            return CommandOutcome(sysid, name, False, None,
                                  f"no COMMAND_ACK after {attempts} attempt(s) of {timeout_s} s "
                                  f"({waited:.2f} s)", attempts, None)
        finally:
            if self._pending.get(key) is pending:
                del self._pending[key]

    async def _next_ack(self, pending: _Pending, timeout_s: float) -> CommandAck | None:
        """The next ACK for ``pending``, or None once ``timeout_s`` have passed on the clock."""
        if not pending.acks.empty():
            return pending.acks.get_nowait()
        get = asyncio.ensure_future(pending.acks.get())
        timer = asyncio.ensure_future(self._clock.sleep(timeout_s))
        try:
            await asyncio.wait((get, timer), return_when=asyncio.FIRST_COMPLETED)
        finally:
            get.cancel()
            timer.cancel()
        # An ACK that arrived together with the timeout still counts (nothing is dropped).
        return get.result() if get.done() and not get.cancelled() else None
