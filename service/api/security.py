"""Bearer-token check: required for control endpoints and /ws when bound off loopback."""

from __future__ import annotations

import secrets

from fastapi import HTTPException, Request, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

_bearer = HTTPBearer(auto_error=False, description="required when not bound to loopback")


def _expected(request: Request | WebSocket) -> str | None:
    station = request.app.state.station
    token: str | None = station.token
    return token if station.config.auth_required else None


def token_ok(expected: str | None, given: str | None) -> bool:
    if expected is None:
        return True
    return given is not None and secrets.compare_digest(expected.encode(), given.encode())


async def require_control(request: Request) -> None:
    """Dependency of every mutating endpoint."""
    expected = _expected(request)
    if expected is None:
        return
    creds: HTTPAuthorizationCredentials | None = await _bearer(request)
    if not token_ok(expected, creds.credentials if creds else None):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            detail="a valid bearer token is required for control endpoints",
                            headers={"WWW-Authenticate": "Bearer"})


def websocket_allowed(ws: WebSocket) -> bool:
    expected = _expected(ws)
    given = ws.query_params.get("token")
    if given is None:
        header = ws.headers.get("authorization", "")
        if header.lower().startswith("bearer "):
            given = header[7:].strip()
    return token_ok(expected, given)
