"""End to end: a mixed PX4 + ArduPilot fleet, and a vehicle lost mid-flight."""

import asyncio
import contextlib
import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets

from service.config import ServiceConfig
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]

TIME_SCALE = 1.5


async def wait_fleet(c, n, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        vs = (await c.get("/api/fleet")).json()["vehicles"]
        if len(vs) >= n and all(v["position"] is not None for v in vs):
            return vs
        await asyncio.sleep(0.1)
    raise AssertionError(f"fleet of {n} not ready")


async def wait_state(c, states, timeout_s, every=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = (await c.get("/api/mission")).json()
        if every is not None:
            await every(m)
        if m["state"] in states:
            return m
        assert m["state"] != "aborted", m
        await asyncio.sleep(0.1)
    raise AssertionError(f"mission did not reach {states}: {m}")


async def test_mixed_px4_and_ardupilot_fleet_flies_and_lands(tmp_path: Path):
    cfg = ServiceConfig(time_scale=TIME_SCALE, record_dir=tmp_path, altitude_m=4.0)
    autopilots = ["px4"] * 4 + ["ardupilot"] * 4
    async with running_service(cfg, count=8, autopilots=autopilots) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        vehicles = await wait_fleet(c, 8)
        assert sorted(v["autopilot"] for v in vehicles) == sorted(autopilots)
        mission = {"type": "waypoints", "altitude_m": 4.0, "end": "land",
                   # Line abreast as they stand (homes 5 m apart east): no crossing paths.
                   "formation": {"offsets": [[0.0, 5.0 * i - 17.5, 0.0] for i in range(8)]},
                   "waypoints": [{"position": [8.0, 17.5, -4.0], "speed": 1.5},
                                 {"position": [16.0, 17.5, -4.0], "speed": 1.5}]}
        r = await c.put("/api/mission", json=mission)
        assert r.status_code == 200, r.text
        assert (await c.post("/api/mission/start")).status_code == 200
        modes = {}

        async def note_modes(m):
            if m["state"] == "flying":
                for v in (await c.get("/api/fleet")).json()["vehicles"]:
                    modes[v["id"]] = v["mode"]

        await wait_state(c, {"landing"}, 120, note_modes)
        final = await wait_state(c, {"completed"}, 60)
        metrics = (await c.get("/api/metrics")).json()
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
    assert final["progress"] == 1.0
    assert metrics["collisions"] == 0, metrics
    # Each personality was flown in its own offboard mode.
    by_id = {v["id"]: v["autopilot"] for v in vehicles}
    assert {modes[i] for i in modes if by_id[i] == "px4"} == {"OFFBOARD"}
    assert {modes[i] for i in modes if by_id[i] == "ardupilot"} == {"GUIDED"}
    assert all(v["landed_state"] == "on_ground" or not v["armed"] for v in fleet)
    # Every vehicle got to the end of the path (north of the last waypoint minus the formation).
    assert min(v["position"][0] for v in fleet) > 8.0


@pytest.mark.parametrize("which", ["rear", "front"])
async def test_vehicle_lost_mid_flight_becomes_an_obstacle(tmp_path: Path, which: str):
    """A vehicle of the square goes silent; the other three fly on.

    ``rear``: nobody has to pass it. ``front``: it is lost ahead on a follower's track, the
    follower has to leave the formation around its obstacle (while the reference governor slows
    the fleet down) and then close up again."""
    cfg = ServiceConfig(time_scale=TIME_SCALE, record_dir=tmp_path, altitude_m=5.0,
                        heartbeat_timeout_s=2.0)
    events: list[dict] = []
    async with running_service(cfg, count=4) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        await wait_fleet(c, 4)

        async def watch():
            async with websockets.connect(svc.ws_url, max_size=None) as ws:
                async for raw in ws:
                    msg = json.loads(raw)
                    if msg["type"] == "event":
                        events.append(msg)

        watcher = asyncio.create_task(watch())
        mission = {"type": "waypoints", "altitude_m": 5.0, "formation": {"spacing_m": 3.0},
                   "waypoints": [{"position": [30.0, 7.5, -5.0], "speed": 1.5}]}
        mission["waypoints"].insert(0, {"position": [2.0, 7.5, -5.0], "speed": 1.5})
        assert (await c.put("/api/mission", json=mission)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200
        await wait_state(c, {"flying"}, 60)
        await asyncio.sleep(6.0 / TIME_SCALE)          # well into the first leg
        vehicles = (await c.get("/api/fleet")).json()["vehicles"]
        pick = min if which == "rear" else max                # by north position
        lost_id = pick(vehicles, key=lambda v: v["position"][0])["id"]
        await svc.fleet.stop_vehicle(lost_id - 1)      # sysid i + 1 is stub i: it goes silent
        distances: list[float] = []      # from the others to where vehicle 1 went silent
        clearances: list[float] = []     # from the others to the surface of its obstacle
        obstacle = {}

        async def track(m):
            obs = (await c.get("/api/obstacles")).json()["obstacles"]
            lost = [o for o in obs if o["source"] == "lost_vehicle"]
            vehicles = (await c.get("/api/fleet")).json()["vehicles"]
            last = np.array(next(v for v in vehicles if v["id"] == lost_id)["position"][:2])
            for v in vehicles:
                if v["id"] != lost_id and v["position"] is not None:
                    p = np.array(v["position"][:2])
                    distances.append(float(np.linalg.norm(p - last)))
                    if lost:
                        obstacle.update(lost[0])
                        clearances.append(float(np.linalg.norm(p - np.array(lost[0]["center"])))
                                          - lost[0]["radius"])

        final = await wait_state(c, {"holding"}, 120, track)
        metrics = (await c.get("/api/metrics")).json()
        watcher.cancel()
        with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
            await watcher
    assert final["state"] == "holding"
    assert any(e["kind"] == "link_lost" and e["vehicle"] == lost_id for e in events), events
    assert obstacle["id"] == f"lost-{lost_id}" and obstacle["radius"] >= 2 * 0.3 + 0.2
    # The others kept clear of where that vehicle went silent (its last reported position).
    # Rear: never closer than 2 r_drone + margin = 0.8 m, and never inside its obstacle.
    # Front (the follower passes it): never closer than 2 r_drone = 0.6 m, no collision.
    bound = 0.8 if which == "rear" else 0.6
    assert distances and min(distances) >= bound, min(distances)
    if which == "rear":
        assert clearances and min(clearances) >= 0.0, min(clearances)
    assert metrics["collisions"] == 0, metrics
