"""A clock for tests that run the bridge over real sockets (not a test module itself).

Traffic over UDP takes real time, so the bridge's loops keep their real sleeps; what the test
skips is the waiting for a window to pass: :meth:`JumpingClock.jump` moves the time the bridge
reads forward at once, as a stalled process would see it. Tests without sockets use
:class:`mavlink_bridge.clock.ManualClock`, which also drives the sleeps.
"""

from __future__ import annotations

from mavlink_bridge.clock import MonotonicClock


class JumpingClock(MonotonicClock):
    """The real monotonic clock plus the jumps the test has made."""

    def __init__(self) -> None:
        self.skew = 0.0

    def now(self) -> float:
        return super().now() + self.skew

    def jump(self, seconds: float) -> None:
        if not seconds >= 0:
            raise ValueError(f"a clock only moves forward: jump({seconds!r})")
        self.skew += seconds
