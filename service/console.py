"""What an operator running ``formation-gcs serve`` reads on the console.

Every service event (mission state changes, fallbacks, solver failures, link and vehicle events,
the STATUSTEXTs the vehicles send) goes to the standard ``logging`` logger
``formation_gcs.events`` at the event's own level, after the same throttling the dashboard gets
(at most one fallback/solver line per kind per half second), and :func:`report_status` writes one
``formation_gcs.status`` line every ``STATUS_EVERY_S`` wall seconds::

    mission flying 42%, vehicles 4 ok 0 lost, tick 10.0 Hz, solve p95 14.2 ms,
    formation error 0.05 m

``serve --log-level warning`` keeps only warnings and errors. Nothing here touches the events
file: that is the runtime's and has every event.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

EVENT_LOGGER = "formation_gcs.events"
STATUS_LOGGER = "formation_gcs.status"
STATUS_EVERY_S = 10.0
LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
          "error": logging.ERROR}
# The bridge logs a link loss itself (with how long it was silent); one line is enough.
NOT_LOGGED = frozenset({"link_lost"})

_events = logging.getLogger(EVENT_LOGGER)
_status = logging.getLogger(STATUS_LOGGER)


def log_event(kind: str, message: str, level: str) -> None:
    """One service event as a console line."""
    if kind not in NOT_LOGGED:
        _events.log(LEVELS.get(level, logging.INFO), "%s", message)


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} ms"


def status_line(runtime: Any, tick_hz: float | None) -> str:
    """The status of a running service in one line (works before the loop has started)."""
    mission = runtime.mission
    if mission is not None:
        state = mission.state.value
        progress = mission.progress()
        what = f"{state} {progress * 100:.0f}%" if progress else state
    else:
        what = "idle"
    snapshot = runtime.bridge.snapshot() if runtime.bridge is not None else {}
    lost = sum(1 for st in snapshot.values() if st.lost)
    m = runtime.loop.metrics if runtime.loop is not None else None
    p95 = m.solve_ms.summary()["p95"] if m is not None else None
    err = m.formation_error_m if m is not None else None
    return (f"mission {what}, vehicles {len(snapshot) - lost} ok {lost} lost, "
            f"tick {'-' if tick_hz is None else f'{tick_hz:.1f} Hz'}, solve p95 {_ms(p95)}, "
            f"formation error {'-' if err is None else f'{err:.2f} m'}")


async def report_status(runtime: Any, every_s: float = STATUS_EVERY_S, *,
                        clock: Callable[[], float] = time.monotonic,
                        sleep: Callable[[float], Awaitable[Any]] = asyncio.sleep) -> None:
    """Log :func:`status_line` every ``every_s`` wall seconds until cancelled. The tick rate is
    measured over the interval, in ticks per simulated second (wall time * time scale), so it
    reads the configured rate when the loop keeps up and less when it falls behind."""
    last_wall, last_ticks = clock(), _ticks(runtime)
    while True:
        await sleep(every_s)
        wall, ticks = clock(), _ticks(runtime)
        scale = float(runtime.config.time_scale)
        hz = (ticks - last_ticks) / ((wall - last_wall) * scale) if wall > last_wall else None
        last_wall, last_ticks = wall, ticks
        try:
            _status.info("%s", status_line(runtime, hz))
        except Exception as exc:  # a status line must never end the service
            _status.warning("status unavailable: %r", exc)


def _ticks(runtime: Any) -> int:
    return int(runtime.loop.metrics.ticks) if runtime.loop is not None else 0
