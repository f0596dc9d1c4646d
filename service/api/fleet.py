"""/api/fleet: vehicle states and fleet-wide commands."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body

from service.api.deps import CONTROL, RuntimeDep
from service.api.models import FleetCommand, FleetCommandResult, Outcome
from service.frames import vehicle_json

router = APIRouter(prefix="/api/fleet", tags=["fleet"])

OptionalCommand = Annotated[FleetCommand | None, Body()]


@router.get("")
async def get_fleet(rt: RuntimeDep) -> dict[str, Any]:
    view = rt.fleet_view()
    vehicles = []
    for s in sorted(view.vehicles):
        v = vehicle_json(view.vehicles[s])
        if s in view.response_models:
            v["response_model"] = view.response_models[s]
        vehicles.append(v)
    out: dict[str, Any] = {"vehicles": vehicles,
                           "origin": list(view.origin) if view.origin is not None else None}
    if view.admission is not None:
        # Heard but not (yet) admitted: not vehicles, shown so an operator sees who is talking.
        out["candidates"] = list(view.admission.candidates)
        out["unadmitted_frames"] = view.admission.unadmitted_frames
        out["sources"] = view.admission.sources
    return out


@router.post("/{command}", dependencies=CONTROL, response_model=FleetCommandResult)
async def fleet_command(command: Literal["arm", "disarm", "takeoff", "land", "hold"],
                        rt: RuntimeDep, body: OptionalCommand = None) -> FleetCommandResult:
    body = body or FleetCommand()
    results = await rt.fleet_command(command, body.ids, body.altitude_m)
    return FleetCommandResult(outcomes=[Outcome(id=r.id, command=r.command, ok=r.ok,
                                                detail=r.detail) for r in results])
