"""/api/obstacles: scenario, operator-added and lost-vehicle obstacles."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Path, Request, Response

from service import bounds as B
from service.api.deps import CONTROL
from service.api.geo import fleet_plane
from service.api.models import ObstacleIn, ObstacleList, ObstacleOut
from service.control.obstacles import ObstacleRecord
from service.errors import Conflict
from service.frames import obstacle_json
from service.mission.qgc_plan import geo_to_ned

router = APIRouter(prefix="/api/obstacles", tags=["obstacles"])
ObstacleId = Path(max_length=100)


def _record(body: ObstacleIn, rt: Any) -> ObstacleRecord:
    center = tuple(body.center) if body.center else None
    vertices = tuple(tuple(v) for v in body.vertices) if body.vertices else None
    z_min, z_max = body.z_min, body.z_max
    if body.geo:
        # Converted once, here: the store and the controller only ever see fleet NED.
        plane = fleet_plane(rt)
        ref = body.alt_ref
        if body.center_geo is not None:
            n, e, _ = geo_to_ned(plane, *body.center_geo, 0.0, "home", "center_geo")
            center = (n, e)
        if body.vertices_geo is not None:
            vertices = tuple(geo_to_ned(plane, lat, lon, 0.0, "home", f"vertices_geo.{i}")[:2]
                             for i, (lat, lon) in enumerate(body.vertices_geo))
        if body.alt_max is not None:
            z_min = geo_to_ned(plane, plane.lat0, plane.lon0, body.alt_max, ref, "alt_max")[2]
        if body.alt_min is not None:
            z_max = geo_to_ned(plane, plane.lat0, plane.lon0, body.alt_min, ref, "alt_min")[2]
    return ObstacleRecord(
        id="", kind=body.kind, center=center, radius=body.radius, vertices=vertices,
        velocity=tuple(body.velocity), z_min=z_min, z_max=z_max, source="api")


@router.get("", response_model=ObstacleList)
async def list_obstacles(request: Request) -> Any:
    rt = request.app.state.runtime
    return {"obstacles": [obstacle_json(o) for o in rt.obstacles.list(rt.now())]}


@router.post("", dependencies=CONTROL, status_code=201, response_model=ObstacleOut)
async def add_obstacle(body: ObstacleIn, request: Request) -> Any:
    rt = request.app.state.runtime
    record = _record(body, rt)
    if rt.obstacles.count("api") >= B.OBSTACLES_MAX:
        raise Conflict(f"{B.OBSTACLES_MAX} operator obstacles are stored already: delete some "
                       "before adding more")
    rec = rt.obstacles.add(record, rt.now())
    rt.emit("obstacle", f"obstacle {rec.id} added", "info", None)
    return obstacle_json(rt.obstacles.get(rec.id, rt.now()))


@router.get("/{obstacle_id}", response_model=ObstacleOut)
async def get_obstacle(request: Request, obstacle_id: str = ObstacleId) -> Any:
    rt = request.app.state.runtime
    return obstacle_json(rt.obstacles.get(obstacle_id, rt.now()))


@router.put("/{obstacle_id}", dependencies=CONTROL, response_model=ObstacleOut)
async def put_obstacle(body: ObstacleIn, request: Request,
                       obstacle_id: str = ObstacleId) -> Any:
    rt = request.app.state.runtime
    rec = rt.obstacles.put(obstacle_id, _record(body, rt), rt.now())
    rt.emit("obstacle", f"obstacle {obstacle_id} moved", "info", None)
    return obstacle_json(rec)


@router.delete("/{obstacle_id}", dependencies=CONTROL, status_code=204)
async def delete_obstacle(request: Request, obstacle_id: str = ObstacleId) -> Response:
    rt = request.app.state.runtime
    rec = rt.obstacles.get(obstacle_id, rt.now())
    if rec.source == "lost_vehicle" and rt.mission.machine.airborne_control:
        raise Conflict(f"{obstacle_id} is a lost vehicle: it cannot be removed while flying")
    rt.obstacles.delete(obstacle_id)
    rt.emit("obstacle", f"obstacle {obstacle_id} removed", "info", None)
    return Response(status_code=204)
