"""/api/mission: the mission description and its lifecycle commands."""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Literal

from fastapi import APIRouter, Request

from service.api.deps import CONTROL
from service.api.geo import fleet_plane
from service.api.models import FormationModel, MissionIn, MissionModel, MissionStatus, WaypointModel
from service.errors import Conflict
from service.mission.qgc_plan import geo_to_ned, parse_plan, plan_to_spec
from service.mission.spec import MissionSpec, Waypoint

router = APIRouter(prefix="/api/mission", tags=["mission"])


def _waypoints(m: MissionIn, rt: Any) -> tuple[Waypoint, ...]:
    plane = fleet_plane(rt) if any(w.geo for w in m.waypoints) else None
    out = []
    for i, w in enumerate(m.waypoints):
        if w.position is not None:
            out.append(Waypoint(tuple(w.position), w.speed))
        else:
            assert plane is not None and w.lat is not None and w.lon is not None
            assert w.alt is not None
            out.append(Waypoint(geo_to_ned(plane, w.lat, w.lon, w.alt, w.alt_ref,
                                           f"waypoints.{i}"), w.speed))
    return tuple(out)


def to_spec(m: MissionIn, rt: Any) -> MissionSpec:
    """The request -> a validated MissionSpec (nothing is changed until it is built)."""
    offsets = tuple(tuple(o) for o in m.formation.offsets) if m.formation.offsets else None
    if m.plan is not None:
        plan = parse_plan(m.plan)
        spec = plan_to_spec(plan, fleet_plane(rt), altitude_m=m.altitude_m, offsets=offsets,
                            spacing_m=m.formation.spacing_m,
                            end=m.end if "end" in m.model_fields_set else None)
        return replace(spec, reengage=m.reengage)
    assert m.altitude_m is not None
    return MissionSpec(type=m.type, altitude_m=m.altitude_m, waypoints=_waypoints(m, rt),
                       offsets=offsets, spacing_m=m.formation.spacing_m, end=m.end,
                       reengage=m.reengage)


def to_model(spec: MissionSpec) -> MissionModel:
    return MissionModel(
        type=spec.type, altitude_m=spec.altitude_m,
        waypoints=[WaypointModel(position=w.position, speed=w.speed) for w in spec.waypoints],
        formation=FormationModel(offsets=list(spec.offsets) if spec.offsets else None,
                                 spacing_m=spec.spacing_m),
        end=spec.end, reengage=spec.reengage)


def status(rt: Any) -> dict[str, Any]:
    drv = rt.mission
    return {"state": drv.state.value, "mission": to_model(drv.spec) if drv.spec else None,
            "progress": drv.progress(), "elapsed_s": drv.elapsed(),
            "message": drv.machine.message, "allowed": _allowed(rt),
            "reference_delay_s": round(drv.reference_delay_s, 3),
            "controlled": sorted(drv.supervisor.engaged),
            "released": {str(k): v for k, v in sorted(drv.supervisor.released.items())},
            "excluded": {str(k): v for k, v in sorted(drv.supervisor.excluded.items())}}


def _allowed(rt: Any) -> list[str]:
    allowed = list(rt.mission.machine.allowed())
    if rt.replay is not None:
        # A replay owns the display and no vehicle is ours to fly: start would answer 409.
        allowed = [c for c in allowed if c != "start"]
    return allowed


@router.get("", response_model=MissionStatus)
async def get_mission(request: Request) -> Any:
    return status(request.app.state.runtime)


@router.put("", dependencies=CONTROL, response_model=MissionStatus)
async def put_mission(body: MissionIn, request: Request) -> Any:
    rt = request.app.state.runtime
    rt.mission.set_mission(to_spec(body, rt))
    return status(rt)


@router.post("/{command}", dependencies=CONTROL, response_model=MissionStatus)
async def mission_command(command: Literal["start", "pause", "resume", "abort", "land"],
                          request: Request) -> Any:
    rt = request.app.state.runtime
    if command == "start":
        if rt.replay is not None:
            raise Conflict("cannot start a mission while a replay is running")
        rt.check_ready_to_start()
    rt.mission.command(command)
    return status(rt)
