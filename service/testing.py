"""A whole service on real sockets for tests and demos: stub vehicles over UDP, the runtime, and
uvicorn on an ephemeral port; ``async with running_service(...) as svc`` gives its base URL.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from service.config import ServiceConfig


@dataclass
class RunningService:
    runtime: Any
    fleet: Any                 # sim_sitl_stub.StubFleet (None without stubs)
    base_url: str
    ws_url: str
    server: Any


async def _start_http(app: Any, host: str) -> tuple[Any, asyncio.Task[None], int]:
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host=host, port=0, log_level="warning",
                                           lifespan="off", ws="websockets-sansio"))
    task = asyncio.create_task(server.serve(), name="uvicorn")
    while not server.started:
        if task.done():
            task.result()
        await asyncio.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    return server, task, port


def simulated_wall_clock(fleet: Any) -> Callable[[], float]:
    """Wall-equivalent seconds of the stub fleet's simulated clock, for the service's loop.

    The stubs' clock slips after a stall (a scheduler tick advances at most
    ``MAX_TICK_WALL_S``), so a CPU-starved or GIL-blocked process does not give the vehicles a
    giant physics step. A service on the wall clock would, after the same stall, find its
    mission reference ahead of vehicles that did not move, and fall further behind at every
    stall: on a loaded machine the flight degrades and stretches (the reference governor slows
    down) until a test's time budget runs out. On this clock both slip alike, like SITL lockstep.
    Between the stubs' ticks it advances with the monotonic clock (capped the same way), so it
    is continuous and never goes back.
    """
    from sim_sitl_stub.clock import MAX_TICK_WALL_S

    clock = fleet.clock
    scale = clock.time_scale
    base = time.monotonic()
    offset: list[float] = []      # wall s from here to the fleet's first tick, once known

    def now() -> float:
        last = clock._last_wall
        if last is None:          # the stubs have not started: plain monotonic time
            return time.monotonic() - base
        if not offset:
            offset.append(last - base)
        extra = min(max(time.monotonic() - last, 0.0), MAX_TICK_WALL_S)
        return offset[0] + clock.now / scale + extra

    return now


@contextlib.asynccontextmanager
async def running_service(config: ServiceConfig, *, count: int = 4,
                          autopilots: Sequence[str] | None = None,
                          stub_overrides: dict[str, Any] | None = None,
                          solver_factory: Any = None, record_dir: Path | None = None,
                          ) -> AsyncIterator[RunningService]:
    from service.app import create_app
    from service.runtime import Runtime
    from service.startup import configured_scenario
    from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port

    fleet = None
    if count:
        base = free_udp_base_port(count)
        config = replace(config, stub=count, stub_base_port=base,
                         record_dir=record_dir or config.record_dir)
        links = tuple(f"udpin://127.0.0.1:{base + i}" for i in range(count))
        stub_cfg = StubConfig(time_scale=config.time_scale, **(stub_overrides or {}))
        fleet = StubFleet(count, stub_cfg, base_port=base, autopilots=autopilots)
    else:
        links = config.links
    kwargs: dict[str, Any] = {"links": links, "scenario": configured_scenario(config)}
    if fleet is not None:
        kwargs["clock"] = simulated_wall_clock(fleet)
    if solver_factory is not None:
        kwargs["solver_factory"] = solver_factory
    runtime = Runtime(config, **kwargs)
    task = None
    server = None
    try:
        await runtime.start()
        if fleet is not None:
            await fleet.start()
        app = create_app(runtime.station, serve_web=False)
        # Always loopback: a test of the off-loopback rules (config.host = 0.0.0.0) must not
        # open a port on every interface of the machine running it.
        server, task, port = await _start_http(app, "127.0.0.1")
        host = "127.0.0.1"
        yield RunningService(runtime, fleet, f"http://{host}:{port}", f"ws://{host}:{port}/ws",
                             server)
    finally:
        try:
            if server is not None and task is not None:
                server.should_exit = True
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await asyncio.wait_for(task, 5.0)
        finally:
            try:
                await runtime.stop()
            finally:
                if fleet is not None:
                    await fleet.stop()
