"""The bridge's time: the :class:`Clock` it reads and sleeps on (injected; real by default), and
the offset between one vehicle's boot clock and the GCS clock with its link latency (no I/O).

A :class:`Clock` gives wall seconds (monotonic) and sleeps on them. The bridge, its vehicles and
the tlog writer read time only from the one they are given, so a test drives them with a
:class:`ManualClock` instead of sleeping, and vehicle time is that clock times ``time_scale``.

Telemetry carries the autopilot's ``time_boot_ms``; the GCS knows only when a packet arrived.
``arrival - time_boot = offset + delay`` with ``delay >= 0``, so the minimum of that difference
over a sliding window (the minimum-delay envelope) is the offset plus the smallest delay seen:
jitter and queueing only ever add to it, and the envelope ignores them. TIMESYNC round trips
(PX4 and ArduPilot answer a request ``tc1 = 0`` with their own time in ``tc1`` and our ``ts1``
echoed) remove the remaining floor: the reply was stamped half a round trip before it arrived
(NTP's symmetric-path assumption), which gives the offset itself and the one-way latency
``~ RTT / 2`` each way. The round trip with the smallest RTT in its window is the one least
disturbed by queueing, so it defines the offset; the median RTT is the latency to expect.

A boot clock that goes backwards (reboot, or the 49-day wrap of ``time_boot_ms``) or a sample
far above the envelope (the vehicle rebooted while silent and came back with a later boot time)
starts the estimate again.

:class:`ClockSync` takes all times as seconds on one clock chosen by the caller (the bridge's
vehicle time), and never reads a clock itself.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import statistics
import time
from collections import deque
from dataclasses import dataclass
from typing import Literal, Protocol

ClockSource = Literal["timesync", "envelope"]

class Clock(Protocol):
    """Wall seconds, monotonic, and a way to wait on them."""

    def now(self) -> float:
        """Seconds on this clock (an arbitrary origin; never goes back)."""
        ...

    async def sleep(self, seconds: float) -> None:
        """Return once ``seconds`` have passed on this clock."""
        ...


class MonotonicClock:
    """The real clock: ``time.monotonic`` and ``asyncio.sleep`` (the product default)."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


MONOTONIC = MonotonicClock()


class ManualClock:
    """A clock that moves only when :meth:`advance` moves it: sleepers wake as their time comes,
    in order, so a test runs an hour of timeouts and periodic loops without waiting for them."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._order = itertools.count()   # sleepers due at the same time wake in sleep order

    def now(self) -> float:
        return self._now

    async def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)   # still a point where other tasks run, as asyncio.sleep(0)
            return
        wake = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (self._now + seconds, next(self._order), wake))
        await wake

    def advance(self, seconds: float) -> None:
        """Move time on by ``seconds`` (>= 0) and wake every sleeper that is then due; they run
        at the caller's next ``await``."""
        if not seconds >= 0:
            raise ValueError(f"a clock only moves forward: advance({seconds!r})")
        self._now += seconds
        while self._sleepers and self._sleepers[0][0] <= self._now:
            wake = heapq.heappop(self._sleepers)[2]
            if not wake.done():      # a cancelled sleeper's future is done already
                wake.set_result(None)

    @property
    def sleepers(self) -> int:
        """Sleeps still waiting (cancelled ones included until their time passes)."""
        return len(self._sleepers)


ENVELOPE_WINDOW_S = 5.0      # the floor is re-found this often (clock drift, route changes)
REORDER_TOLERANCE_S = 0.5    # a boot time this far behind the newest is reordering, not a reboot
REBOOT_JUMP_S = 5.0          # arrival - boot this far above the floor: the clock restarted
TIMESYNC_WINDOW = 8          # round trips kept (newest; at 1 Hz, 8 s)
MAX_RTT_S = 5.0              # a reply later than this is from an old request: not used


@dataclass(frozen=True)
class ClockEstimate:
    """A snapshot of the estimate (seconds; offset: GCS time = boot time + offset)."""

    offset_s: float | None
    source: ClockSource | None
    rtt_s: float | None               # median TIMESYNC round trip
    uplink_latency_s: float | None    # GCS -> vehicle, ~ RTT / 2 (None until a round trip)
    resets: int


class ClockSync:
    """Per-vehicle clock offset from telemetry stamps and TIMESYNC round trips."""

    def __init__(self, window_s: float = ENVELOPE_WINDOW_S) -> None:
        self.window_s = window_s
        self._env: deque[tuple[float, float]] = deque()   # (arrival, arrival - boot), increasing
        self._newest_boot: float | None = None
        self._trips: deque[tuple[float, float]] = deque(maxlen=TIMESYNC_WINDOW)  # (rtt, offset)
        self.resets = 0

    def reset(self) -> None:
        self._env.clear()
        self._trips.clear()
        self._newest_boot = None
        self.resets += 1

    def on_sample(self, time_boot_s: float, arrival_s: float) -> bool:
        """A telemetry stamp ``time_boot_s`` that arrived at ``arrival_s``; True if the estimate
        restarted (reboot detected)."""
        restarted = False
        newest = self._newest_boot
        floor = self._envelope()
        value = arrival_s - time_boot_s
        if newest is not None and (time_boot_s < newest - REORDER_TOLERANCE_S
                                   or (floor is not None and value - floor > REBOOT_JUMP_S)):
            self.reset()
            restarted = True
        if self._newest_boot is None or time_boot_s > self._newest_boot:
            self._newest_boot = time_boot_s
        env = self._env
        while env and env[-1][1] >= value:
            env.pop()
        env.append((arrival_s, value))
        while env[0][0] < arrival_s - self.window_s:
            env.popleft()
        return restarted

    def on_timesync(self, sent_s: float, vehicle_time_s: float, arrival_s: float) -> None:
        """A TIMESYNC reply: our request left at ``sent_s``, the vehicle stamped its reply with
        ``vehicle_time_s`` (its boot clock), it arrived at ``arrival_s``."""
        rtt = arrival_s - sent_s
        if not 0.0 <= rtt <= MAX_RTT_S:
            return
        self._trips.append((rtt, 0.5 * (sent_s + arrival_s) - vehicle_time_s))

    def _envelope(self) -> float | None:
        return self._env[0][1] if self._env else None

    @property
    def offset_s(self) -> float | None:
        floor = self._envelope()
        if self._trips:
            best = min(self._trips)[1]
            # No packet arrives before it was sent: the offset is never above the envelope.
            return best if floor is None else min(best, floor)
        return floor

    @property
    def source(self) -> ClockSource | None:
        if self._trips:
            return "timesync"
        return "envelope" if self._env else None

    @property
    def rtt_s(self) -> float | None:
        return statistics.median(r for r, _ in self._trips) if self._trips else None

    def to_gcs(self, time_boot_s: float) -> float | None:
        """A boot-clock time on the GCS clock (None until a sample has been seen)."""
        offset = self.offset_s
        return None if offset is None else time_boot_s + offset

    def estimate(self) -> ClockEstimate:
        rtt = self.rtt_s
        return ClockEstimate(self.offset_s, self.source, rtt,
                             None if rtt is None else 0.5 * rtt, self.resets)
