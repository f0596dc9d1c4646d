"""GET /api/health and GET /api/metrics: what the control loop, its watchdog and the links say.

Pure readings of the parts the runtime owns; nothing here changes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from mavlink_bridge import BridgeStats, VehicleState
from service.control.loop import ControlLoop
from service.control.watchdog import Watchdog

HEALTH_WINDOW_S = 10.0            # wall s: errors / failures this recent make the service degraded


def last_tick_age(loop: ControlLoop | None) -> float | None:
    if loop is None or loop.last_good_tick_wall is None:
        return None
    return round(loop.clock() - loop.last_good_tick_wall, 3)


def recent_loop_error(loop: ControlLoop | None) -> str | None:
    """The loop's last error if it came after the last completed tick (failing, not stuck)."""
    if loop is None or not loop.error_walls:
        return None
    good = loop.last_good_tick_wall
    return loop.metrics.last_error if good is None or loop.error_walls[-1] > good else None


def mavlink_integrity(stats: BridgeStats) -> dict[str, Any]:
    """What /api/metrics says about the MAVLink traffic that was refused, and why."""
    t = stats.total
    return {"frames_in": t.packets_in, "bad_crc": t.bad_crc, "parse_errors": t.parse_errors,
            "signature_rejected": {"total": t.signature_rejected,
                                   "unsigned": getattr(t, "unsigned", 0),
                                   "bad_signature": getattr(t, "bad_signature", 0)},
            "duplicate_sysid": t.duplicate_sysid, "drops": t.drops,
            "unadmitted_frames": stats.unadmitted_frames,
            "unadmitted_sources": len(stats.sources or {}),
            "inconsistent_heartbeats": stats.inconsistent_heartbeats}


def metrics(loop: ControlLoop, stats: BridgeStats | None, watchdog: Watchdog | None,
            restarts: int) -> dict[str, Any]:
    out: dict[str, Any] = dict(loop.metrics.as_dict())
    if stats is not None:
        out["mavlink"] = mavlink_integrity(stats)
    out["last_tick_age_s"] = last_tick_age(loop)
    out["loop_restarts"] = restarts
    out["watchdog_stalls"] = watchdog.stalls if watchdog else 0
    return out


def health(loop: ControlLoop | None, dog: Watchdog | None,
           vehicles: Mapping[int, VehicleState], mission_state: str,
           mission_message: str | None, restarts: int) -> dict[str, Any]:
    """healthy / degraded / stopped, with the reasons."""
    reasons: list[str] = []
    status = "healthy"
    age = last_tick_age(loop)
    ticking = bool(loop is not None and loop.running and dog is not None
                   and not dog.stalled and age is not None and age <= dog.stall_s)
    if loop is None or not loop.running:
        status = "stopped"
        reasons.append("control loop is not running")
    elif dog is not None and dog.stalled:
        status = "stopped"
        reasons.append(dog.reason or "control loop stalled")
    elif age is None:
        status = "degraded"
        reasons.append("control loop has not completed a tick yet")
    elif dog is not None and age > dog.stall_s:
        status = "stopped"
        reasons.append(f"no tick completed for {age:.1f} s")
    errors = loop.recent_errors(HEALTH_WINDOW_S) if loop else 0
    failures = loop.recent_solver_failures(HEALTH_WINDOW_S) if loop else 0
    consecutive = loop.consecutive_solver_failures if loop else 0
    solver_failing = consecutive > 0
    if errors:
        reasons.append(f"{errors} control tick(s) failed in the last {HEALTH_WINDOW_S:g} s "
                       f"(last: {loop.metrics.last_error if loop else None})")
    if solver_failing:
        reasons.append(f"solver failing: {consecutive} failed solve(s) in a row")
    elif failures:
        reasons.append(f"{failures} failed solve(s) in the last {HEALTH_WINDOW_S:g} s")
    overloaded = bool(loop is not None and loop.metrics.overloaded)
    if overloaded:
        reasons.append("controller overloaded: most recent solves missed their deadline")
    lost = [s for s, st in sorted(vehicles.items()) if st.lost]
    suspect = [s for s, st in sorted(vehicles.items()) if st.suspect]
    if lost:
        reasons.append(f"vehicle(s) {lost} lost")
    if suspect:
        reasons.append(f"vehicle(s) {suspect} suspect (implausible position)")
    if status == "healthy" and (errors or solver_failing or failures or lost or suspect
                                or overloaded):
        status = "degraded"
    m = loop.metrics if loop else None
    return {
        "status": status, "reasons": reasons,
        "loop": {"running": bool(loop and loop.running), "ticking": ticking,
                 "last_tick_age_s": age, "ticks": m.ticks if m else 0,
                 "loop_errors": m.loop_errors if m else 0,
                 "recent_errors": errors, "window_s": HEALTH_WINDOW_S,
                 "last_error": m.last_error if m else None,
                 "restarts": restarts},
        "watchdog": {"stalled": bool(dog and dog.stalled),
                     "reason": dog.reason if dog else None,
                     "stall_after_s": dog.stall_s if dog else None,
                     "stalls": dog.stalls if dog else 0},
        "solver": {"failing": solver_failing, "consecutive_failures": consecutive,
                   "recent_failures": failures, "overloaded": overloaded},
        "vehicles": {"lost": lost, "suspect": suspect},
        "mission": {"state": mission_state, "message": mission_message},
    }
