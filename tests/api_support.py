"""A real service (no vehicles) on its own event loop in a thread, for synchronous clients:
hypothesis examples, schemathesis and Playwright drive it with plain blocking calls."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from conftest import free_udp_port

from service.config import ServiceConfig
from service.testing import running_service

ORIGIN = (47.397742, 8.545594, 488.0)


@dataclass
class Live:
    base_url: str
    runtime: Any
    loop: asyncio.AbstractEventLoop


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


def live_fixture() -> Any:
    """A module-scoped ``live`` fixture: one :func:`live_service` (own record dir) per test module.
    Assign it to the name ``live`` in the module: ``live = live_fixture()``."""

    @pytest.fixture(scope="module")
    def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
        with live_service(tmp_path_factory.mktemp("rec")) as svc:
            yield svc

    return live


def http_fixture(timeout_s: float) -> Any:
    """A module-scoped ``http`` fixture: a blocking httpx client on the module's ``live`` service
    with ``timeout_s`` per request. Assign it to the name ``http``: ``http = http_fixture(10)``."""

    @pytest.fixture(scope="module")
    def http(live: Live) -> Iterator[httpx.Client]:
        with httpx.Client(base_url=live.base_url, timeout=timeout_s) as c:
            yield c

    return http
