"""The control loop's watchdog: a separate task that holds the fleet when the loop stops ticking.

The loop itself catches every exception inside a tick (see ``ControlLoop.tick``); what it cannot
catch is not ticking at all: its task gone, an await that does not come back, or every tick
failing. Once no tick has *completed* for ``hold_after_s`` it streams a position hold to every
vehicle the loop controls at every check (PX4 leaves OFFBOARD after COM_OF_LOSS_T = 1 s
without setpoints, so waiting for the full second would be too late); when that lasts more
than ``stall_s`` wall seconds it declares the loop stalled and tells the mission, which goes to
``holding`` with the reason; it says so once more when ticks complete again.

It runs on the same event loop, so it cannot act while that loop is blocked; it tells such a
freeze (its own checks late too) from a stalled control loop and does not blame the loop for it.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Protocol

STALL_S = 1.0           # wall s without a completed tick: the loop is stalled
HOLD_AFTER_S = 0.3      # wall s without a completed tick: position holds start streaming
CHECK_S = 0.1           # wall s between checks (hold setpoints go out at this rate while stalled)
FROZEN_S = 0.5          # a check this late means the whole event loop was frozen, not the tick


class Supervised(Protocol):
    """What the watchdog needs of the control loop."""

    last_good_tick_wall: float | None
    running: bool

    def hold_controlled(self) -> list[int]: ...


class Watchdog:
    def __init__(self, loop: Supervised, *, on_stall: Callable[[str, list[int]], None],
                 on_recover: Callable[[str], None],
                 last_error: Callable[[], str | None] = lambda: None,
                 while_stalled: Callable[[str], None] = lambda reason: None,
                 stall_s: float = STALL_S, hold_after_s: float = HOLD_AFTER_S,
                 check_s: float = CHECK_S,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep) -> None:
        self.loop = loop
        self.on_stall = on_stall
        self.on_recover = on_recover
        self.last_error = last_error      # the loop's recent error, None when there is none
        self.while_stalled = while_stalled   # every check during a stall (after on_stall)
        self.stall_s = stall_s
        self.hold_after_s = min(hold_after_s, stall_s)
        self.keepalive_holds = 0                  # checks that sent holds before a stall
        self.check_s = check_s
        self.clock = clock
        self.sleep = sleep
        self.stalled_since: float | None = None   # wall time the current stall was declared
        self.reason: str | None = None
        self.stalls = 0                           # stalls declared since start
        self._armed_at = clock()
        self._last_check: float | None = None

    @property
    def stalled(self) -> bool:
        return self.stalled_since is not None

    def tick_age(self) -> float:
        """Wall s since the last completed tick (since the watchdog started if none yet)."""
        last = self.loop.last_good_tick_wall
        return self.clock() - (self._armed_at if last is None else last)

    def check(self) -> None:
        """One check (``run`` calls this every ``check_s``; tests call it directly)."""
        now = self.clock()
        frozen = self._last_check is not None and now - self._last_check > self.check_s + FROZEN_S
        self._last_check = now
        age = self.tick_age()
        if frozen and not self.stalled:
            # The event loop itself did not run (CPU starvation, a blocking call): the control
            # loop had no chance either; it ticks at once now that the event loop runs again.
            return
        if age <= self.stall_s:
            if self.stalled:
                self.stalled_since = None
                self.on_recover(f"control loop ticking again after {self.reason}")
                self.reason = None
            elif age > self.hold_after_s:
                self.keepalive_holds += 1
                self.loop.hold_controlled()
            return
        if not self.stalled:
            error = self.last_error()
            if not self.loop.running:
                why = "control loop stalled (its task is not running)"
            elif error is not None:
                why = f"control loop failing: {error}"
            else:
                why = "control loop stalled"
            self.reason = f"{why}; no tick completed for {age:.1f} s"
            self.stalled_since = now
            self.stalls += 1
            self.on_stall(self.reason, self.loop.hold_controlled())
            return
        self.loop.hold_controlled()
        assert self.reason is not None
        self.while_stalled(self.reason)

    async def run(self) -> None:
        while True:
            await self.sleep(self.check_s)
            self.check()
