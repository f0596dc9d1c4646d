"""GET /api/health and the supervised loop end to end: a faulty obstacle and a stalled solver
injected directly into a running service (stub vehicles over UDP) while a mission flies."""

import asyncio
import time
from pathlib import Path

import httpx
import pytest

from service.config import ServiceConfig
from service.mpc import Cylinder
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(180)]


async def wait_for(c: httpx.AsyncClient, what, timeout_s: float):
    """Poll until ``what(c)`` returns something truthy (generous timeouts, no timing asserts)."""
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = await what(c)
        if last:
            return last
        await asyncio.sleep(0.1)
    raise AssertionError(f"condition not met in {timeout_s} s: {last}")


async def mission_in(c, states):
    m = (await c.get("/api/mission")).json()
    assert m["state"] != "aborted", m
    return m if m["state"] in states else None


async def test_health_shape_when_idle(tmp_path: Path):
    cfg = ServiceConfig(time_scale=2.0, record_dir=tmp_path)
    async with running_service(cfg, count=1) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        h = await wait_for(c, lambda c: _health_if(c, lambda h: h["loop"]["ticking"]), 20)
        assert h["status"] in ("healthy", "degraded")
        assert h["loop"]["loop_errors"] == 0 and h["watchdog"]["stalled"] is False
        m = (await c.get("/api/metrics")).json()
        assert m["loop_errors"] == 0 and m["last_error"] is None
        assert m["last_tick_age_s"] is not None


async def _health_if(c, pred):
    h = (await c.get("/api/health")).json()
    return h if pred(h) else None


async def test_faulty_obstacle_and_stalled_solver_hold_the_fleet_and_say_so(tmp_path: Path):
    cfg = ServiceConfig(time_scale=1.0, record_dir=tmp_path, altitude_m=4.0)
    async with running_service(cfg, count=2) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        rt = svc.runtime
        await wait_for(c, lambda c: _health_if(c, lambda h: h["loop"]["ticking"]), 20)
        mission = {"type": "waypoints", "altitude_m": 4.0,
                   "waypoints": [{"position": [0.0, 0.0, -4.0], "speed": 1.0},
                                 {"position": [60.0, 0.0, -4.0], "speed": 1.0}]}
        assert (await c.put("/api/mission", json=mission)).status_code == 200
        await wait_for(c, lambda c: _ready(c, 2), 20)
        assert (await c.post("/api/mission/start")).status_code == 200
        await wait_for(c, lambda c: mission_in(c, {"flying"}), 60)

        # 1. Every tick fails: an obstacle whose speed overflows (stored behind the API's back).
        # A scenario's obstacles are stored as given (no scenario here: nothing else replaced).
        rt.obstacles.load_scenario((Cylinder(id="obs-bad", center=(700.0, 700.0), radius=1.0,
                                             velocity=(1e308, 0.0)),), t0=rt.now() - 1.0)
        m = await wait_for(c, lambda c: mission_in(c, {"holding"}), 20)
        assert "control loop failing" in m["message"] and "ObstacleError" in m["message"], m
        assert m["progress"] < 1.0                   # it did not reach its goal: no claim it did
        h = (await c.get("/api/health")).json()
        assert h["status"] == "stopped" and h["watchdog"]["stalled"], h
        ticks = (await c.get("/api/metrics")).json()["ticks"]
        await asyncio.sleep(0.5)
        metrics = (await c.get("/api/metrics")).json()
        assert metrics["ticks"] > ticks                # the loop goes on: numbers are not stale
        assert metrics["loop_errors"] > 0 and "ObstacleError" in metrics["last_error"]
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        assert all(v["mode"] == "OFFBOARD" for v in fleet), fleet   # hold stream kept them

        # Back to ticking: degraded (recent errors), the mission stays holding.
        rt.obstacles.delete("obs-bad")
        h = await wait_for(c, lambda c: _health_if(c, lambda h: not h["watchdog"]["stalled"]), 20)
        assert h["status"] == "degraded" and h["loop"]["recent_errors"] > 0, h
        assert (await c.get("/api/mission")).json()["state"] == "holding"

        # 2. A tick that never completes (the solver call does not come back).
        release = asyncio.Event()
        real_solve = rt.loop.worker.solve

        async def stuck(request, deadline_s):
            await release.wait()
            return await real_solve(request, deadline_s)

        rt.loop.worker.solve = stuck
        h = await wait_for(c, lambda c: _health_if(c, lambda h: h["watchdog"]["stalled"]), 20)
        assert h["status"] == "stopped", h
        assert h["watchdog"]["reason"].startswith("control loop stalled"), h
        m = (await c.get("/api/mission")).json()
        assert m["state"] == "holding" and "control loop stalled" in m["message"], m
        await asyncio.sleep(1.0)
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        assert all(v["mode"] == "OFFBOARD" for v in fleet), fleet
        events = [e for e in rt.recent_events if e["kind"] == "watchdog"]
        assert events and events[-1]["level"] == "error"
        rt.loop.worker.solve = real_solve
        release.set()
        await wait_for(c, lambda c: _health_if(c, lambda h: h["loop"]["ticking"]), 20)


async def _ready(c, n):
    vs = (await c.get("/api/fleet")).json()["vehicles"]
    return len(vs) >= n and all(v["position"] is not None for v in vs)
