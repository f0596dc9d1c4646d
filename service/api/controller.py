"""/api/controller (MPC settings, applied at the next tick) and /api/metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.api.deps import CONTROL, RuntimeDep
from service.api.models import ControllerUpdate
from service.control.settings import SettingsError

router = APIRouter(tags=["controller"])


@router.get("/api/controller")
async def get_controller(rt: RuntimeDep) -> dict[str, Any]:
    return rt.settings.as_dict()


@router.put("/api/controller", dependencies=CONTROL)
async def put_controller(body: ControllerUpdate, rt: RuntimeDep) -> dict[str, Any]:
    current = rt.settings.as_dict()
    changes = body.model_dump(exclude_none=True)
    for key in ("dt", "tick_hz", "methods"):
        if key in changes:
            value = changes.pop(key)
            if value != current[key]:
                raise SettingsError(key, f"read-only (is {current[key]!r})")
    rt.settings.update(changes)
    rt.emit("controller", f"controller settings changed: {sorted(changes)}", "info", None,
            changes=changes)
    return rt.settings.as_dict()


@router.get("/api/metrics")
async def get_metrics(rt: RuntimeDep) -> dict[str, Any]:
    return rt.metrics()
