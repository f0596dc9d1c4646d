"""/api/obstacles: scenario, operator-added and lost-vehicle obstacles."""

from __future__ import annotations

from fastapi import APIRouter, Path, Response

from service import bounds as B
from service.api.deps import CONTROL, RuntimeDep
from service.api.geo import fleet_plane
from service.api.models import ObstacleIn, ObstacleList, ObstacleOut
from service.control.obstacles import ObstacleRecord
from service.errors import Conflict
from service.frames import obstacle_json
from service.mission.qgc_plan import geo_to_ned
from service.station import Station

router = APIRouter(prefix="/api/obstacles", tags=["obstacles"])
ObstacleId = Path(max_length=100)


def _record(body: ObstacleIn, rt: Station) -> ObstacleRecord:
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


def _out(rec: ObstacleRecord) -> ObstacleOut:
    return ObstacleOut.model_validate(obstacle_json(rec))


@router.get("", response_model=ObstacleList)
async def list_obstacles(rt: RuntimeDep) -> ObstacleList:
    return ObstacleList(obstacles=[_out(o) for o in rt.obstacles.list(rt.now())])


@router.post("", dependencies=CONTROL, status_code=201, response_model=ObstacleOut)
async def add_obstacle(body: ObstacleIn, rt: RuntimeDep) -> ObstacleOut:
    record = _record(body, rt)
    if rt.obstacles.count("api") >= B.OBSTACLES_MAX:
        raise Conflict(f"{B.OBSTACLES_MAX} operator obstacles are stored already: delete some "
                       "before adding more")
    return _out(rt.add_obstacle(record))


@router.get("/{obstacle_id}", response_model=ObstacleOut)
async def get_obstacle(rt: RuntimeDep, obstacle_id: str = ObstacleId) -> ObstacleOut:
    return _out(rt.obstacles.get(obstacle_id, rt.now()))


@router.put("/{obstacle_id}", dependencies=CONTROL, response_model=ObstacleOut)
async def put_obstacle(body: ObstacleIn, rt: RuntimeDep,
                       obstacle_id: str = ObstacleId) -> ObstacleOut:
    return _out(rt.move_obstacle(obstacle_id, _record(body, rt)))


@router.delete("/{obstacle_id}", dependencies=CONTROL, status_code=204)
async def delete_obstacle(rt: RuntimeDep, obstacle_id: str = ObstacleId) -> Response:
    rt.remove_obstacle(obstacle_id)
    return Response(status_code=204)
