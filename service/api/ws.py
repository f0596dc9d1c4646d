"""WS /ws: a state frame per control tick and events, through a per-client bounded queue."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect, status

from service.api.deps import get_runtime
from service.api.security import websocket_allowed

router = APIRouter()


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def encode(message: dict[str, Any]) -> str:
    """Strict JSON (non-finite numbers become null rather than invalid ``NaN`` tokens)."""
    try:
        return json.dumps(message, allow_nan=False)
    except ValueError:
        return json.dumps(_clean(message), allow_nan=False)


@router.websocket("/ws")
async def websocket(ws: WebSocket) -> None:
    if not websocket_allowed(ws):
        await ws.close(code=status.WS_1008_POLICY_VIOLATION, reason="bearer token required")
        return
    await ws.accept()
    sub = get_runtime(ws).hub.subscribe()

    async def drain_client() -> None:
        # Client messages are ignored; reading them is how a disconnect is noticed.
        while True:
            await ws.receive_text()

    reader = asyncio.create_task(drain_client())
    try:
        while not reader.done():
            getter = asyncio.ensure_future(sub.get())
            done, _ = await asyncio.wait({getter, reader}, return_when=asyncio.FIRST_COMPLETED)
            if getter not in done:
                getter.cancel()
                break
            await ws.send_text(encode(getter.result()))
    except (WebSocketDisconnect, RuntimeError, ValueError):
        pass
    finally:
        sub.close()
        reader.cancel()
        with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, Exception):
            await reader
