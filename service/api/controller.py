"""/api/controller (MPC settings, applied at the next tick; the controller kind and engine,
switched between two ticks) and /api/metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.api.deps import CONTROL, RuntimeDep
from service.api.models import ControllerUpdate
from service.control.settings import SettingsError
from service.station import Station

router = APIRouter(tags=["controller"])


def _controller_state(rt: Station) -> dict[str, Any]:
    from service.engines import ENGINE_NAMES, ray_available

    engines = [e for e in ENGINE_NAMES if e != "ray" or ray_available()]
    return {**rt.settings.as_dict(), "controller": rt.controller_kind, "engine": rt.engine_kind,
            "controllers": ["centralized", "distributed"], "engines": engines}


async def _switch(rt: Station, changes: dict[str, Any]) -> dict[str, Any]:
    """Switch controller / engine if asked to; the changes actually made."""
    from service.engines import ray_available

    controller = changes.pop("controller", rt.controller_kind)
    engine = changes.pop("engine", rt.engine_kind)
    if (controller, engine) == (rt.controller_kind, rt.engine_kind):
        return {}
    if engine == "ray" and not ray_available():
        raise SettingsError("engine", "ray is not installed (pip install -e '.[cluster]')")
    avoidance = changes.get("avoidance", rt.settings.config.avoidance)
    if controller == "distributed" and avoidance != "polyhedral":
        raise SettingsError("controller", f"distributed implements the polyhedral avoidance "
                                          f"method only, the controller flies {avoidance!r}")
    try:
        await rt.switch_controller(controller, engine)
    except Exception as exc:  # the build failed: nothing was swapped
        raise SettingsError("engine" if controller == "distributed" else "controller",
                            f"could not build {controller} ({engine}): "
                            f"{type(exc).__name__}: {exc}") from None
    return {"controller": controller, "engine": engine}


@router.get("/api/controller")
async def get_controller(rt: RuntimeDep) -> dict[str, Any]:
    return _controller_state(rt)


@router.put("/api/controller", dependencies=CONTROL)
async def put_controller(body: ControllerUpdate, rt: RuntimeDep) -> dict[str, Any]:
    current = _controller_state(rt)
    changes = body.model_dump(exclude_none=True)
    for key in ("dt", "tick_hz", "methods", "controllers", "engines"):
        if key in changes:
            value = changes.pop(key)
            if value != current[key]:
                raise SettingsError(key, f"read-only (is {current[key]!r})")
    switched = await _switch(rt, changes)
    if changes:
        rt.settings.update(changes)
        rt.emit("controller", f"controller settings changed: {sorted(changes)}", "info", None,
                changes=changes)
    if switched:
        rt.emit("controller", f"controller switched to {switched['controller']} "
                f"({switched['engine']} engine)", "info", None, changes=switched)
    return _controller_state(rt)


@router.get("/api/metrics")
async def get_metrics(rt: RuntimeDep) -> dict[str, Any]:
    return rt.metrics()
