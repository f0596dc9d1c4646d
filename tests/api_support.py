"""A real service (no vehicles) on its own event loop in a thread, for synchronous clients:
hypothesis examples, schemathesis and Playwright drive it with plain blocking calls."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.config import ServiceConfig
from service.testing import running_service

ORIGIN = (47.397742, 8.545594, 488.0)


@dataclass
class Live:
    base_url: str
    runtime: Any
    loop: asyncio.AbstractEventLoop


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def live_service(record_dir: Path, *, origin: tuple[float, float, float] | None = ORIGIN,
                 scenario: str = "case2") -> Iterator[Live]:
    ready = threading.Event()
    box: dict[str, Any] = {}
    cfg = ServiceConfig(links=(f"udpin://127.0.0.1:{free_udp_port()}",), scenario=scenario,
                        record_dir=record_dir, origin=origin)

    async def main() -> None:
        stop = asyncio.Event()
        box["stop"] = stop
        async with running_service(cfg, count=0) as svc:
            box["live"] = Live(svc.base_url, svc.runtime, asyncio.get_running_loop())
            ready.set()
            await stop.wait()

    def run() -> None:
        try:
            asyncio.run(main())
        except BaseException as exc:  # handed to the caller, not lost in the thread
            box["error"] = exc
            ready.set()

    thread = threading.Thread(target=run, name="live-service", daemon=True)
    thread.start()
    try:
        assert ready.wait(30), "service did not start"
        if "error" in box:
            raise box["error"]
        yield box["live"]
    finally:
        if "live" in box:
            box["live"].loop.call_soon_threadsafe(box["stop"].set)
        thread.join(30)
