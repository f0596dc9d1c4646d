"""/api/mission: the mission description and its lifecycle commands."""

from __future__ import annotations

from dataclasses import replace
from typing import Literal, cast

from fastapi import APIRouter

from service.api.deps import CONTROL, RuntimeDep
from service.api.geo import fleet_plane
from service.api.models import (
    FormationModel,
    MissionIn,
    MissionModel,
    MissionStateName,
    MissionStatus,
    WaypointModel,
)
from service.mission.qgc_plan import geo_to_ned, parse_plan, plan_to_spec
from service.mission.spec import MissionSpec, Waypoint
from service.station import Station

router = APIRouter(prefix="/api/mission", tags=["mission"])


def _waypoints(m: MissionIn, rt: Station) -> tuple[Waypoint, ...]:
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


def to_spec(m: MissionIn, rt: Station) -> MissionSpec:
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


def status(rt: Station) -> MissionStatus:
    r = rt.mission_status()
    return MissionStatus(
        state=cast(MissionStateName, r.state), mission=to_model(r.spec) if r.spec else None,
        progress=r.progress, elapsed_s=r.elapsed_s, message=r.message, allowed=r.allowed,
        reference_delay_s=r.reference_delay_s, controlled=r.controlled,
        released={str(k): v for k, v in r.released.items()},
        excluded={str(k): v for k, v in r.excluded.items()})


@router.get("", response_model=MissionStatus)
async def get_mission(rt: RuntimeDep) -> MissionStatus:
    return status(rt)


@router.put("", dependencies=CONTROL, response_model=MissionStatus)
async def put_mission(body: MissionIn, rt: RuntimeDep) -> MissionStatus:
    rt.set_mission(to_spec(body, rt))
    return status(rt)


@router.post("/{command}", dependencies=CONTROL, response_model=MissionStatus)
async def mission_command(command: Literal["start", "pause", "resume", "abort", "land"],
                          rt: RuntimeDep) -> MissionStatus:
    rt.mission_command(command)
    return status(rt)
