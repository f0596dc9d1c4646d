"""The body cap middleware (service/api/limits.py) on its own, as ASGI."""

from __future__ import annotations

import asyncio
from typing import Any

from service.api import limits
from service.api.limits import BodyLimit


class App:
    def __init__(self) -> None:
        self.bodies: list[bytes] = []
        self.active = 0
        self.overlapped = False

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        self.active += 1
        self.overlapped |= self.active > 1
        body = b""
        while True:
            msg = await receive()
            body += msg.get("body", b"")
            if not msg.get("more_body"):
                break
        await asyncio.sleep(0.01)
        self.bodies.append(body)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})
        self.active -= 1


async def call(mw: BodyLimit, chunks: list[bytes], length: int | None = None) -> int:
    headers = [] if length is None else [(b"content-length", str(length).encode())]
    scope = {"type": "http", "method": "PUT", "path": "/x", "headers": headers}
    queue = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1}
             for i, c in enumerate(chunks)]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return queue.pop(0) if queue else {"type": "http.disconnect"}

    async def send(msg: dict[str, Any]) -> None:
        sent.append(msg)

    await mw(scope, receive, send)
    return sent[0]["status"]


async def test_over_the_cap_is_413_and_never_reaches_the_app():
    app = App()
    mw = BodyLimit(app, max_bytes=1000)
    assert await call(mw, [b"x" * 10], length=1001) == 413
    assert await call(mw, [b"x" * 400] * 3) == 413            # chunked, no Content-Length
    assert await call(mw, [b"{}"], length=2) == 200
    assert app.bodies == [b"{}"]


async def test_a_body_within_the_cap_arrives_whole():
    app = App()
    mw = BodyLimit(app, max_bytes=1000)
    assert await call(mw, [b"a" * 300, b"b" * 300, b"c" * 300]) == 200
    assert app.bodies == [b"a" * 300 + b"b" * 300 + b"c" * 300]


async def test_large_bodies_are_handled_one_at_a_time(monkeypatch):
    monkeypatch.setattr(limits, "LARGE_BODY_BYTES", 100)
    app = App()
    mw = BodyLimit(app, max_bytes=10_000)
    statuses = await asyncio.gather(*(call(mw, [b"y" * 500]) for _ in range(4)),
                                    *(call(mw, [b"s"]) for _ in range(4)))
    assert statuses == [200] * 8 and len(app.bodies) == 8
    # the small ones ran beside the large ones; no two large ones ever did
    large = BodyLimit(App(), max_bytes=10_000)
    await asyncio.gather(*(call(large, [b"y" * 500]) for _ in range(4)))
    assert not large.app.overlapped
