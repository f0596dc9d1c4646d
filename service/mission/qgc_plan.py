"""QGroundControl ``.plan`` files: their waypoint items as the formation's path.

A .plan is JSON (``{"fileType": "Plan", "mission": {"items": [...], ...}}``). Each item is a
``SimpleItem`` (one MAVLink mission item: ``command``, ``frame``, ``params`` with lat, lon, alt at
``params[4..6]``) or a ``ComplexItem`` (survey, corridor scan, structure scan: QGC expands those
into many items only when it uploads them). The formation flies a path of points, so:

* NAV_WAYPOINT (16) becomes a waypoint; DO_CHANGE_SPEED (178) sets the speed of the legs after it;
* NAV_TAKEOFF (22) is skipped (the service takes the fleet off itself) and sets the formation
  altitude if the request does not; NAV_LAND (21) as the last item makes the mission end in land;
* anything else, and every ComplexItem, is refused with the item's index and why.

Frames: 3 / 6 (GLOBAL_RELATIVE_ALT[_INT]) are altitudes above home, taken as the fleet origin;
0 / 5 (GLOBAL[_INT]) are AMSL. Terrain-relative and local frames are refused. The result is in
latitude/longitude; :func:`to_ned` converts it once, with the bridge's own frame conversion.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from mavlink_bridge.frames import LocalTangentPlane
from service import bounds as B
from service.errors import InvalidField
from service.mission.spec import MissionEnd, MissionSpec, Waypoint

NAV_WAYPOINT = 16
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178
COMMAND_NAMES = {16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 18: "NAV_LOITER_TURNS",
                 19: "NAV_LOITER_TIME", 20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND",
                 22: "NAV_TAKEOFF", 82: "NAV_SPLINE_WAYPOINT", 84: "NAV_VTOL_TAKEOFF",
                 85: "NAV_VTOL_LAND", 93: "NAV_DELAY", 177: "DO_JUMP", 178: "DO_CHANGE_SPEED",
                 201: "DO_SET_ROI", 206: "DO_SET_CAM_TRIGG_DIST", 2000: "IMAGE_START_CAPTURE"}
RELATIVE_FRAMES = {3: "GLOBAL_RELATIVE_ALT", 6: "GLOBAL_RELATIVE_ALT_INT"}
AMSL_FRAMES = {0: "GLOBAL", 5: "GLOBAL_INT"}
DEFAULT_SPEED_MPS = 3.0

AltRef = Literal["home", "amsl"]


class PlanError(InvalidField):
    """A .plan cannot be flown as a formation path (HTTP 422); ``field`` locates the item."""


@dataclass(frozen=True)
class GeoWaypoint:
    lat: float
    lon: float
    alt: float
    alt_ref: AltRef
    speed: float


@dataclass(frozen=True)
class QgcPlan:
    waypoints: tuple[GeoWaypoint, ...]
    takeoff_altitude_m: float | None       # NAV_TAKEOFF altitude above home, if relative
    ends_with_land: bool


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise PlanError(field, "must be a finite number")
    return float(value)


def _command_name(command: int) -> str:
    return f"{command} ({COMMAND_NAMES[command]})" if command in COMMAND_NAMES else str(command)


def _initial_speed(mission: dict[str, Any], field: str) -> float:
    # Multicopters fly hoverSpeed in QGC; cruiseSpeed is for fixed wing.
    for key in ("hoverSpeed", "cruiseSpeed"):
        if mission.get(key) is not None:
            speed = _number(mission[key], f"{field}.{key}")
            if not 0 < speed <= B.SPEED_MAX_MPS:
                raise PlanError(f"{field}.{key}", f"{speed} m/s: must be in (0, "
                                f"{B.SPEED_MAX_MPS}]")
            return speed
    return DEFAULT_SPEED_MPS


def parse_plan(doc: Any, field: str = "plan") -> QgcPlan:
    """A .plan document (parsed JSON) -> its path in latitude/longitude; errors name the item."""
    if not isinstance(doc, dict):
        raise PlanError(field, "a QGroundControl .plan is a JSON object")
    if doc.get("fileType", "Plan") != "Plan":
        raise PlanError(f"{field}.fileType", f"{str(doc.get('fileType'))[:40]!r}: not a .plan")
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise PlanError(f"{field}.mission.items", "a .plan needs mission.items (a list)")
    items = mission["items"]
    if len(items) > B.PLAN_ITEMS_MAX:
        raise PlanError(f"{field}.mission.items", f"{len(items)} items: at most "
                        f"{B.PLAN_ITEMS_MAX}")
    speed = _initial_speed(mission, f"{field}.mission")
    waypoints: list[GeoWaypoint] = []
    takeoff_alt: float | None = None
    land_at: int | None = None
    for i, item in enumerate(items):
        where = f"{field}.mission.items.{i}"
        if not isinstance(item, dict):
            raise PlanError(where, "each item is a JSON object")
        kind = item.get("type")
        if kind == "ComplexItem":
            what = str(item.get("complexItemType", "complex item"))[:40]
            raise PlanError(where, f"a ComplexItem ({what}) cannot be flown as a formation "
                            "path: only SimpleItems are; convert it to waypoints in "
                            "QGroundControl")
        if kind != "SimpleItem":
            raise PlanError(f"{where}.type", f"{str(kind)[:40]!r}: expected SimpleItem")
        command = item.get("command")
        if isinstance(command, bool) or not isinstance(command, int):
            raise PlanError(f"{where}.command", "must be an integer (a MAV_CMD)")
        if land_at is not None:
            raise PlanError(where, f"item after NAV_LAND (item {land_at}): land must be last")
        params = item.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise PlanError(f"{where}.params", "must be a list of 7 values")
        if command == DO_CHANGE_SPEED:
            new = _number(params[1], f"{where}.params.1")
            if new == -1:          # MAVLink: -1 = no change
                continue
            if not 0 < new <= B.SPEED_MAX_MPS:
                raise PlanError(f"{where}.params.1", f"speed {new} m/s: must be in (0, "
                                f"{B.SPEED_MAX_MPS}]")
            speed = new
            continue
        if command not in (NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND):
            raise PlanError(f"{where}.command", f"{_command_name(command)} is not supported: "
                            "the formation flies NAV_WAYPOINT (16) items, with NAV_TAKEOFF, "
                            "NAV_LAND and DO_CHANGE_SPEED around them")
        frame = item.get("frame")
        if frame in RELATIVE_FRAMES:
            alt_ref: AltRef = "home"
        elif frame in AMSL_FRAMES:
            alt_ref = "amsl"
        else:
            raise PlanError(f"{where}.frame", f"{str(frame)[:20]}: only frames 3/6 (altitude "
                            "relative to home) and 0/5 (AMSL) are supported")
        if command == NAV_LAND:
            land_at = i
            continue
        alt = _number(params[6], f"{where}.params.6")
        if command == NAV_TAKEOFF:
            if waypoints:
                raise PlanError(where, "NAV_TAKEOFF after a waypoint: take-off comes first")
            if alt_ref == "home":
                takeoff_alt = alt
            continue
        lat = _number(params[4], f"{where}.params.4")
        lon = _number(params[5], f"{where}.params.5")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise PlanError(f"{where}.params", f"({lat}, {lon}) is not a latitude/longitude")
        waypoints.append(GeoWaypoint(lat, lon, alt, alt_ref, speed))
    if not waypoints:
        raise PlanError(f"{field}.mission.items", "no NAV_WAYPOINT (16) item: nothing to fly")
    return QgcPlan(tuple(waypoints), takeoff_alt, land_at is not None)


def read_plan(path: Path) -> QgcPlan:
    """A .plan file -> :class:`QgcPlan`; errors say which file and why."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise PlanError("mission", f"cannot read {path}: {exc}") from exc
    return parse_plan(doc, "plan")


def geo_to_ned(plane: LocalTangentPlane, lat: float, lon: float, alt: float, alt_ref: AltRef,
               field: str) -> tuple[float, float, float]:
    """Latitude/longitude (+ altitude above home or AMSL) -> fleet NED, within the bounds."""
    amsl = alt if alt_ref == "amsl" else plane.alt0 + alt
    north, east, down = plane.to_ned(lat, lon, amsl)
    if not B.position_ok((north, east, down)):
        raise InvalidField(field, f"({lat}, {lon}, {alt} m {alt_ref}) is "
                           f"{math.hypot(north, east) / 1000:.1f} km from the fleet origin or "
                           f"{-down:.0f} m above it: must be within {B.HORIZONTAL_M / 1000:.0f} km")
    return (north, east, down)


def altitude_above_home(plane: LocalTangentPlane, wp: GeoWaypoint) -> float:
    return wp.alt if wp.alt_ref == "home" else wp.alt - plane.alt0


def plan_to_spec(plan: QgcPlan, plane: LocalTangentPlane, *, altitude_m: float | None = None,
                 offsets: tuple[tuple[float, float, float], ...] | None = None,
                 spacing_m: float = 3.0, end: MissionEnd | None = None) -> MissionSpec:
    """A parsed plan -> a waypoints mission in fleet NED around ``plane``'s origin.

    The formation altitude is ``altitude_m`` if given, else the plan's take-off altitude, else
    the first waypoint's height above home; the mission ends in land if the plan ends with
    NAV_LAND (unless ``end`` says otherwise)."""
    wps = tuple(Waypoint(geo_to_ned(plane, w.lat, w.lon, w.alt, w.alt_ref,
                                    f"plan.waypoints.{i}"), w.speed)
                for i, w in enumerate(plan.waypoints))
    if altitude_m is None:
        altitude_m = plan.takeoff_altitude_m or altitude_above_home(plane, plan.waypoints[0])
    if end is None:
        end = "land" if plan.ends_with_land else "hold"
    return MissionSpec(type="waypoints", altitude_m=altitude_m, waypoints=wps, offsets=offsets,
                       spacing_m=spacing_m, end=end)
