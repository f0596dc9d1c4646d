"""The body cap (service/api/limits.py): a refused body is read to its end before the 413, so a
client still sending gets the 413 and not a connection reset (bench/attack/http.py, item 4)."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import uvicorn

from service.api import limits
from service.api.limits import BodyLimit


async def ok_app(scope: Any, receive: Any, send: Any) -> None:
    if scope["type"] == "lifespan":
        while (await receive())["type"] != "lifespan.shutdown":
            pass
        return
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"ok"})


async def refuse(chunks: list[bytes], headers: list[tuple[bytes, bytes]]) -> tuple[int, int]:
    """(status, chunks left unread) for a body over a 1000-byte cap."""
    queue = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1}
             for i, c in enumerate(chunks)]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return queue.pop(0) if queue else {"type": "http.disconnect"}

    async def send(msg: dict[str, Any]) -> None:
        sent.append(msg)

    scope = {"type": "http", "method": "PUT", "path": "/x", "headers": headers}
    await BodyLimit(ok_app, max_bytes=1000)(scope, receive, send)
    return sent[0]["status"], len(queue)


async def test_a_refused_body_is_read_to_its_end_before_the_413() -> None:
    assert await refuse([b"x" * 400] * 10, []) == (413, 0)                    # chunked
    assert await refuse([b"x" * 400] * 10, [(b"content-length", b"4000")]) == (413, 0)


async def test_a_client_waiting_for_100_continue_is_refused_without_reading() -> None:
    headers = [(b"content-length", b"4000"), (b"expect", b"100-continue")]
    assert await refuse([b"x" * 400] * 10, headers) == (413, 10)


async def test_a_trickling_body_is_refused_after_the_drain_time(monkeypatch) -> None:
    monkeypatch.setattr(limits, "DRAIN_MAX_S", 0.05)
    sent: list[dict[str, Any]] = []
    first = True

    async def receive() -> dict[str, Any]:
        nonlocal first
        if first:
            first = False
            return {"type": "http.request", "body": b"x" * 2000, "more_body": True}
        await asyncio.sleep(3600)     # the rest never comes
        raise AssertionError("unreachable")

    async def send(msg: dict[str, Any]) -> None:
        sent.append(msg)

    scope = {"type": "http", "method": "PUT", "path": "/x", "headers": []}
    await asyncio.wait_for(BodyLimit(ok_app, max_bytes=1000)(scope, receive, send), 10)
    assert sent[0]["status"] == 413


async def test_a_10_mb_body_over_tcp_gets_the_413() -> None:
    config = uvicorn.Config(BodyLimit(ok_app, max_bytes=262_144), host="127.0.0.1", port=0,
                            log_level="error", lifespan="off")
    server = uvicorn.Server(config)
    task = asyncio.create_task(server.serve())
    try:
        for _ in range(200):
            if server.started:
                break
            await asyncio.sleep(0.05)
        assert server.started
        port = server.servers[0].sockets[0].getsockname()[1]
        for chunked in (False, True):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            body = b"x" * 10_000_000
            framing = (b"Transfer-Encoding: chunked\r\n" if chunked
                       else b"Content-Length: %d\r\n" % len(body))
            writer.write(b"PUT /x HTTP/1.1\r\nHost: t\r\n" + framing + b"\r\n")
            answer = asyncio.create_task(reader.read())
            with contextlib.suppress(ConnectionError):
                for i in range(0, len(body), 65536):
                    part = body[i:i + 65536]
                    writer.write(b"%x\r\n%s\r\n" % (len(part), part) if chunked else part)
                    await writer.drain()
                if chunked:
                    writer.write(b"0\r\n\r\n")
                    await writer.drain()
            raw = await asyncio.wait_for(answer, 30)
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()
            assert raw.startswith(b"HTTP/1.1 413"), (chunked, raw[:80])
            assert b"larger than" in raw
    finally:
        server.should_exit = True
        await asyncio.wait_for(task, 10)
