"""/api/obstacles: scenario, operator-added and lost-vehicle obstacles."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from service.api.deps import CONTROL
from service.api.models import ObstacleIn, ObstacleList, ObstacleOut
from service.control.obstacles import ObstacleRecord
from service.errors import Conflict
from service.frames import obstacle_json

router = APIRouter(prefix="/api/obstacles", tags=["obstacles"])


def _record(body: ObstacleIn) -> ObstacleRecord:
    return ObstacleRecord(
        id="", kind=body.kind, center=tuple(body.center) if body.center else None,
        radius=body.radius, vertices=tuple(tuple(v) for v in body.vertices)
        if body.vertices else None, velocity=tuple(body.velocity), z_min=body.z_min,
        z_max=body.z_max, source="api")


@router.get("", response_model=ObstacleList)
async def list_obstacles(request: Request) -> Any:
    rt = request.app.state.runtime
    return {"obstacles": [obstacle_json(o) for o in rt.obstacles.list(rt.now())]}


@router.post("", dependencies=CONTROL, status_code=201, response_model=ObstacleOut)
async def add_obstacle(body: ObstacleIn, request: Request) -> Any:
    rt = request.app.state.runtime
    rec = rt.obstacles.add(_record(body), rt.now())
    rt.emit("obstacle", f"obstacle {rec.id} added", "info", None)
    return obstacle_json(rt.obstacles.get(rec.id, rt.now()))


@router.get("/{obstacle_id}", response_model=ObstacleOut)
async def get_obstacle(obstacle_id: str, request: Request) -> Any:
    rt = request.app.state.runtime
    return obstacle_json(rt.obstacles.get(obstacle_id, rt.now()))


@router.put("/{obstacle_id}", dependencies=CONTROL, response_model=ObstacleOut)
async def put_obstacle(obstacle_id: str, body: ObstacleIn, request: Request) -> Any:
    rt = request.app.state.runtime
    rec = rt.obstacles.put(obstacle_id, _record(body), rt.now())
    rt.emit("obstacle", f"obstacle {obstacle_id} moved", "info", None)
    return obstacle_json(rec)


@router.delete("/{obstacle_id}", dependencies=CONTROL, status_code=204)
async def delete_obstacle(obstacle_id: str, request: Request) -> Response:
    rt = request.app.state.runtime
    rec = rt.obstacles.get(obstacle_id, rt.now())
    if rec.source == "lost_vehicle" and rt.mission.machine.airborne_control:
        raise Conflict(f"{obstacle_id} is a lost vehicle: it cannot be removed while flying")
    rt.obstacles.delete(obstacle_id)
    rt.emit("obstacle", f"obstacle {obstacle_id} removed", "info", None)
    return Response(status_code=204)
