"""JSON shapes shared by the REST API and the WebSocket (docs/api.md)."""

from __future__ import annotations

import math
from typing import Any

from service.control.obstacles import ObstacleRecord


def _vec(v: Any) -> list[float] | None:
    if v is None:
        return None
    return [float(x) for x in v]


def vehicle_json(state: Any) -> dict[str, Any]:
    return {
        "id": state.sysid, "autopilot": state.autopilot, "mode": state.mode,
        "armed": bool(state.armed), "landed_state": state.landed_state,
        "position": _vec(state.position), "velocity": _vec(state.velocity),
        "battery": {"voltage": state.battery_voltage, "remaining": state.battery_remaining},
        "link": {"name": state.link, "lost": bool(state.lost),
                 "heartbeat_age_s": _finite(state.heartbeat_age_s),
                 "setpoint_rate_hz": float(state.setpoint_rate_hz),
                 "packets_in": state.packets_in, "packets_out": state.packets_out,
                 "drops": state.drops, "command_rtt_ms": state.command_rtt_ms},
        "delay": delay_json(state),
        # Integrity (issue 8): a suspect vehicle's position is its last trusted fix.
        "suspect": bool(getattr(state, "suspect", False)),
        "foreign": bool(getattr(state, "foreign", False)),
        "rejected_fixes": int(getattr(state, "rejected_fixes", 0)),
    }


def delay_json(state: Any) -> dict[str, Any]:
    """What the delay compensation knows of one vehicle's link (seconds; None: not known)."""
    offset = getattr(state, "clock_offset_s", None)
    return {"latency_s": _finite(getattr(state, "latency_s", None)),
            "uplink_latency_s": _finite(getattr(state, "uplink_latency_s", None)),
            "fix_age_s": _finite(getattr(state, "fix_age_s", None)),
            "clock_offset_known": offset is not None,
            "clock_source": getattr(state, "clock_source", None)}


def _finite(x: float | None) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def obstacle_json(rec: ObstacleRecord) -> dict[str, Any]:
    out: dict[str, Any] = {"id": rec.id, "kind": rec.kind, "velocity": list(rec.velocity),
                           "z_min": rec.z_min, "z_max": rec.z_max, "source": rec.source}
    if rec.kind == "cylinder":
        out["center"] = list(rec.center or ())
        out["radius"] = rec.radius
    else:
        out["vertices"] = [list(v) for v in rec.vertices or ()]
    return out
