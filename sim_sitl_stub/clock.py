"""Simulated time of a fleet: advanced by the scheduler loop, ``time_scale`` sim-s per wall-s."""

from __future__ import annotations

MAX_TICK_WALL_S = 0.1
"""A scheduler tick never advances more than this much wall time: after a stall (CPU starved,
debugger) simulated time slips instead of jumping, so no vehicle sees a giant physics step."""


class SimClock:
    """``now`` is simulated seconds since the fleet was created; read it, never set it."""

    __slots__ = ("_last_wall", "now", "time_scale")

    def __init__(self, time_scale: float) -> None:
        self.time_scale = time_scale
        self.now = 0.0
        self._last_wall: float | None = None

    def tick(self, wall: float) -> float:
        """Advance to wall time ``wall`` (seconds, monotonic); returns the new ``now``."""
        if self._last_wall is not None:
            elapsed = min(max(wall - self._last_wall, 0.0), MAX_TICK_WALL_S)
            self.now += elapsed * self.time_scale
        self._last_wall = wall
        return self.now
