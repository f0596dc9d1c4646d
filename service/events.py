"""Service events: one ``emit`` for the events log, the console, the dashboard and
GET-able recent events, and the bridge's events turned into words.

Every event is written to the session's events log; the dashboard (and the console) get at most
one per THROTTLE_S of each kind in THROTTLED, which a failing solver would otherwise flood.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

from mavlink_bridge import Bridge, BridgeEvent
from service.broadcast import Broadcast
from service.console import log_event
from service.recording import EventLog

THROTTLE_S = 0.5                  # per kind: at most one fallback/solver event per this (wall s)
THROTTLED = ("fallback", "solver_failure", "loop_error")
RECENT_EVENTS = 500
BRIDGE_LEVELS = {"link_lost": "warning", "command_failed": "error", "link_regained": "info",
                 "statustext": "info", "duplicate_sysid": "error",
                 "position_suspect": "warning", "position_trusted": "info"}
WARNING_SEVERITY = 4              # MAV_SEVERITY_WARNING and more severe: shown as a warning


class EventFeed:
    def __init__(self, log: EventLog, hub: Broadcast, now: Callable[[], float],
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.log = log
        self.hub = hub
        self.now = now
        self.wall = wall
        self.recent: deque[dict[str, Any]] = deque(maxlen=RECENT_EVENTS)
        self._throttle: dict[str, float] = {}

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: object) -> None:
        event = {"type": "event", "t": round(self.now(), 3), "kind": kind, "vehicle": vehicle,
                 "message": message, "level": level}
        self.log.write({**event, **extra})
        if kind in THROTTLED:
            wall = self.wall()
            if wall - self._throttle.get(kind, -1e9) < THROTTLE_S:
                return
            self._throttle[kind] = wall
        log_event(kind, message, level)
        self.recent.append(event)
        self.hub.publish(event)


async def pump(bridge: Bridge, feed: EventFeed, *, wanted: Callable[[], bool],
               on_event: Callable[[BridgeEvent], None]) -> None:
    """Emit ``bridge``'s events (in words) until ``wanted()`` is false when one arrives;
    ``on_event`` sees each after it was emitted."""
    queue = bridge.subscribe()
    try:
        while True:
            ev = await queue.get()
            if ev.kind == "packet_error":
                continue
            if not wanted():
                return
            level = BRIDGE_LEVELS.get(ev.kind, "info")
            if ev.kind == "statustext":
                sev = (ev.data or {}).get("severity")
                level = "warning" if isinstance(sev, int) and sev <= WARNING_SEVERITY else "info"
            feed.emit(ev.kind, describe(ev), level, ev.sysid)
            on_event(ev)
    finally:
        bridge.unsubscribe(queue)


def describe(ev: BridgeEvent) -> str:
    d = ev.data or {}
    who = f"vehicle {ev.sysid}" if ev.sysid is not None else "bridge"
    if ev.kind == "statustext":
        return f"{who}: {d.get('text', '')}"
    if ev.kind == "mode_changed":
        return f"{who} mode {d.get('old', '?')} -> {d.get('new', d.get('mode', '?'))}"
    if ev.kind == "armed_changed":
        return f"{who} {'armed' if d.get('armed') else 'disarmed'}"
    if ev.kind == "link_lost":
        return f"{who}: link lost (no heartbeat)"
    if ev.kind == "link_regained":
        return f"{who}: link regained"
    if ev.kind == "vehicle_found":
        return f"{who} found ({d.get('autopilot', 'unknown')}) on {d.get('link', '?')}"
    if ev.kind == "position_suspect":
        return (f"{who}: position fix not trusted ({d.get('detail', '')}); flying on its last "
                "trusted fix")
    if ev.kind == "position_trusted":
        return f"{who}: position fixes consistent again ({d.get('detail', '')})"
    if ev.kind == "command_failed":
        return f"{who}: {d.get('command', 'command')} failed: {d.get('detail', d)}"
    return f"{who}: {ev.kind} {d}" if d else f"{who}: {ev.kind}"

