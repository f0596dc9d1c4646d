"""/api/mission: the mission description and its lifecycle commands."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Request

from service.api.deps import CONTROL
from service.api.models import FormationModel, MissionModel, MissionStatus, WaypointModel
from service.errors import Conflict
from service.mission.spec import MissionSpec, Waypoint

router = APIRouter(prefix="/api/mission", tags=["mission"])


def to_spec(m: MissionModel) -> MissionSpec:
    return MissionSpec(
        type=m.type, altitude_m=m.altitude_m,
        waypoints=tuple(Waypoint(tuple(w.position), w.speed) for w in m.waypoints),
        offsets=tuple(tuple(o) for o in m.formation.offsets) if m.formation.offsets else None,
        spacing_m=m.formation.spacing_m, end=m.end)


def to_model(spec: MissionSpec) -> MissionModel:
    return MissionModel(
        type=spec.type, altitude_m=spec.altitude_m,
        waypoints=[WaypointModel(position=w.position, speed=w.speed) for w in spec.waypoints],
        formation=FormationModel(offsets=list(spec.offsets) if spec.offsets else None,
                                 spacing_m=spec.spacing_m),
        end=spec.end)


def status(rt: Any) -> dict[str, Any]:
    drv = rt.mission
    return {"state": drv.state.value, "mission": to_model(drv.spec) if drv.spec else None,
            "progress": drv.progress(), "elapsed_s": drv.elapsed(),
            "message": drv.machine.message, "allowed": _allowed(rt),
            "reference_delay_s": round(drv.reference_delay_s, 3)}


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
async def put_mission(body: MissionModel, request: Request) -> Any:
    rt = request.app.state.runtime
    rt.mission.set_mission(to_spec(body))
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
