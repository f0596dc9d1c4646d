"""JSON shapes shared by the REST API and the WebSocket (docs/api.md)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from service.control.obstacles import ObstacleRecord, ObstacleStore

if TYPE_CHECKING:
    from service.control.loop import TickReport
    from service.control.metrics import LoopMetrics
    from service.mission.plan import FlightPlan

PATH_EVERY_TICKS = 50   # the reference path goes out when the plan changes and this often
PATH_POINTS = 120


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


class PathThrottle:
    """Sends the reference path (PATH_POINTS points) only when the plan changes, and every
    PATH_EVERY_TICKS ticks for a client that joined meanwhile: it is the largest part of a frame."""

    def __init__(self) -> None:
        self._tick = -PATH_EVERY_TICKS
        self._plan: FlightPlan | None = None
        self._path: list[list[float]] | None = None

    def due(self, tick: int, plan: FlightPlan | None) -> tuple[bool, list[list[float]] | None]:
        """(send it at ``tick``?, the path: None for no plan)."""
        if plan is self._plan and tick - self._tick < PATH_EVERY_TICKS:
            return False, self._path
        self._plan = plan
        self._tick = tick
        self._path = plan.path(PATH_POINTS).round(3).tolist() if plan is not None else None
        return True, self._path


def state_frame(report: TickReport, *, metrics: LoopMetrics | None, plan: FlightPlan | None,
                mission_plan: FlightPlan | None, mission_state: str, progress: float,
                obstacles: ObstacleStore, sensing_range_m: float,
                replay: dict[str, Any] | None, paths: PathThrottle) -> dict[str, Any]:
    """The WS "state" message of one control tick (docs/api.md)."""
    m = metrics
    reference: dict[str, Any] | None = None
    if report.ref_position is not None:
        reference = {"position": report.ref_position, "velocity": report.ref_velocity}
        send, path = paths.due(report.tick, plan)
        if send:
            reference["path"] = path
    vehicles = []
    for sysid in sorted(report.snapshot):
        st = report.snapshot[sysid]
        vehicles.append({
            "id": sysid, "position": list(st.position) if st.position else None,
            "velocity": list(st.velocity) if st.velocity else None, "armed": bool(st.armed),
            "mode": st.mode, "lost": bool(st.lost), "input": report.inputs.get(sysid)})
    waypoints = mission_plan.waypoints.round(3).tolist() if mission_plan is not None else []
    return {
        "type": "state", "t": round(report.t, 3), "tick": report.tick, "vehicles": vehicles,
        "reference": reference, "waypoints": waypoints,
        "plans": {str(k): v for k, v in report.plans.items()},
        # Only what is near the fleet goes out every tick; the full list is GET
        # /api/obstacles, fetched again when obstacles_version changes.
        "obstacles": [obstacle_json(o) for o in report.obstacles],
        "obstacles_version": obstacles.version,
        "obstacles_total": len(obstacles),
        "sensing_range_m": sensing_range_m,
        "mission": {"state": mission_state, "progress": progress},
        "metrics": {
            "solve_ms": m.solve_ms.last if m else None,
            "min_separation_m": m.min_separation_m if m else None,
            "min_clearance_m": m.min_clearance_m if m else None,
            "formation_error_m": m.formation_error_m if m else None,
            "deadline_ms": m.deadline_ms if m else None,
            "input_norms": {str(k): float(np.linalg.norm(v)) for k, v in report.inputs.items()},
            "source": report.source,
        },
        "warnings": report.warnings,
        "replay": replay,
    }
