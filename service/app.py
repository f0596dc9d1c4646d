"""The FastAPI application: API routers, the WebSocket, and the dashboard at /."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from service.api import (
    controller,
    docs,
    errors,
    fleet,
    health,
    mission,
    obstacles,
    recordings,
    ws,
)
from service.api.deps import RuntimeDep
from service.api.limits import BodyLimit
from service.api.models import AuthInfo
from service.station import Station


def web_dir() -> Path | None:
    try:
        path = Path(str(resources.files("web")))
    except (ModuleNotFoundError, TypeError):
        return None
    return path if path.is_dir() else None


def create_app(station: Station, *, serve_web: bool = True) -> FastAPI:
    """The app over ``station`` (a running service: ``Runtime.station``)."""
    app = FastAPI(title="formation-gcs", version="0.1.0",
                  description="MAVLink ground station flying a fleet in formation with one "
                              "centralized MPC. Positions in the fleet NED frame (m).",
                  docs_url=None, redoc_url=None)
    app.state.station = station
    errors.install(app)
    docs.install(app)

    @app.get("/api/auth", response_model=AuthInfo, tags=["auth"])
    async def auth(rt: RuntimeDep) -> AuthInfo:
        return AuthInfo(required=bool(rt.config.auth_required))

    for module in (fleet, mission, obstacles, controller, recordings, health, ws):
        app.include_router(module.router)
    if station.config.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(station.config.cors_origins),
                           allow_methods=["*"], allow_headers=["Authorization", "Content-Type"])
    # Outermost: an oversized body is refused before any other layer reads it.
    app.add_middleware(BodyLimit)
    directory = web_dir() if serve_web else None
    if directory is not None:
        app.mount("/", StaticFiles(directory=directory, html=True), name="web")
    return app
