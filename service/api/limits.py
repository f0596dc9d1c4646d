"""Request body cap (ASGI middleware): 413 before a byte over the cap is parsed.

``Content-Length`` over the cap is refused unparsed; a chunked body is counted as it streams and
refused as soon as it passes the cap, so neither memory nor parse time grows with what a client
sends. Before the 413 goes out, the rest of the body is read and thrown away (up to
DRAIN_MAX_BYTES / DRAIN_MAX_S): a server that closes a connection with unread data resets it, and
the client, still sending, then sees "connection reset" instead of the 413 (a 10 MB body did).
A client that asked ``Expect: 100-continue`` has sent nothing yet and gets the 413 at once.
The largest body within the cap parses and validates in a few milliseconds, short
against the 100 ms control tick that shares the event loop (bench/api_parse.py).

A flood of such bodies would still add up: one client sending them back to back kept the loop
busy enough to slow the tick from 10 to 6.6 Hz. Large bodies are therefore handled one at a
time, each followed by a pause of (1 / LARGE_SHARE - 1) times what it took, so that however many
arrive, handling them takes at most LARGE_SHARE of the loop's time. (A thread would not help:
``json.loads`` and pydantic hold the GIL while they run.)
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.bounds import BODY_MAX_BYTES

LARGE_BODY_BYTES = 16_384        # a mission of ~300 waypoints; smaller bodies pass straight on
LARGE_SHARE = 0.25               # of the event loop's time, at most, for large bodies
PAUSE_MAX_S = 0.5
DRAIN_MAX_BYTES = 64 * 1024 * 1024   # past this (or DRAIN_MAX_S), refuse without reading on
DRAIN_MAX_S = 5.0



class BodyLimit:
    def __init__(self, app: ASGIApp, max_bytes: int = BODY_MAX_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self._large = asyncio.Lock()

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body larger than {self.max_bytes} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    @staticmethod
    async def _drain(receive: Receive, more: bool) -> None:
        """Read and discard what is left of a refused body, bounded in bytes and time."""
        async def discard() -> None:
            left, going = DRAIN_MAX_BYTES, more
            while going and left > 0:
                message = await receive()
                if message["type"] == "http.disconnect":
                    return
                left -= len(message.get("body", b""))
                going = bool(message.get("more_body", False))

        # A client trickling its body is refused after DRAIN_MAX_S; the connection closes anyway.
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(discard(), DRAIN_MAX_S)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers", ()))
        if b"content-length" in headers:
            try:
                declared = int(headers[b"content-length"])
            except ValueError:
                declared = self.max_bytes + 1
            if declared > self.max_bytes:
                expecting = headers.get(b"expect", b"").lower() == b"100-continue"
                if not expecting and declared <= DRAIN_MAX_BYTES:
                    await self._drain(receive, True)
                await self._refuse(send)
                return
        # Read the body here, counting, so that the app only ever sees a body within the cap.
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._drain(receive, bool(message.get("more_body", False)))
                await self._refuse(send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        if size <= LARGE_BODY_BYTES:
            await self.app(scope, replay, send)
            return
        async with self._large:
            t0 = time.perf_counter()
            await self.app(scope, replay, send)
            spent = time.perf_counter() - t0
            await asyncio.sleep(min(PAUSE_MAX_S, spent * (1.0 / LARGE_SHARE - 1.0)))
