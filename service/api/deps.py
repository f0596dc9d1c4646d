"""Shared FastAPI dependencies."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from service.api.security import require_control
from service.station import Station


def get_runtime(conn: HTTPConnection) -> Station:
    """The service behind the app (``create_app``'s station), for HTTP routes and the WS."""
    station: Station = conn.app.state.station
    return station


RuntimeDep = Annotated[Station, Depends(get_runtime)]
CONTROL = [Depends(require_control)]
