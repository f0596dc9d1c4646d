"""/api/health: is the control loop ticking, is anything wrong (healthy / degraded / stopped)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.api.deps import RuntimeDep

router = APIRouter(tags=["health"])


@router.get("/api/health")
async def get_health(rt: RuntimeDep) -> dict[str, Any]:
    # Always 200: the status is in the body, so a dashboard polling it can tell "stopped"
    # from "the service does not answer".
    return rt.health()
