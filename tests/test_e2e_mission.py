"""End to end, the mission against stub autopilots: a late EKF origin, a link that drops and
comes back, a join from a wide line and a landing from a vertical square."""

import asyncio
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.config import ServiceConfig
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]

SEPARATION_M = 2 * 0.3 + 0.2       # 2 r_drone + margin of the default controller settings


async def wait_positions(c: httpx.AsyncClient, n: int, timeout_s: float = 30.0) -> list:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        vs = (await c.get("/api/fleet")).json()["vehicles"]
        if len(vs) >= n and all(v["position"] is not None for v in vs):
            return vs
        await asyncio.sleep(0.05)
    raise AssertionError(f"fleet of {n} has no positions")


async def wait_state(c: httpx.AsyncClient, states: set[str], timeout_s: float,
                     seen: list | None = None) -> dict:
    deadline = time.monotonic() + timeout_s
    m: dict = {}
    while time.monotonic() < deadline:
        m = (await c.get("/api/mission")).json()
        if seen is not None:
            seen.append(m)
        if m["state"] in states:
            return m
        assert m["state"] != "aborted", m
        await asyncio.sleep(0.1)
    raise AssertionError(f"mission did not reach {states}: {m}")


def kinds(runtime) -> list[tuple[str, int | None, str]]:
    return [(e["kind"], e["vehicle"], e["message"]) for e in runtime.recent_events]


async def test_late_ekf_origin_start_waits_for_the_frame_then_flies(tmp_path: Path):
    """ArduCopter has positions long before its EKF origin (no LOCAL_POSITION_NED, HOME_POSITION
    late): a start as soon as the API allows waits, says for what, then flies under the
    controller. Before, the loop died at its first tick (offset not known)."""
    cfg = ServiceConfig(time_scale=4.0, record_dir=tmp_path, altitude_m=4.0)
    # Simulated seconds; wide enough that a cold or loaded start still sees positions (after
    # the 1 s admission) well before the origin.
    stub = {"ready_after_s": 20.0, "home_after_s": 12.0, "origin_after_s": 18.0}
    async with running_service(cfg, count=2, autopilots=["ardupilot"] * 2,
                               stub_overrides=stub) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        await wait_positions(c, 2)
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        assert svc.fleet.time < 12.0                      # positions, but no origin yet
        mission = {"type": "waypoints", "altitude_m": 4.0,
                   "waypoints": [{"position": [0.0, 2.5, -4.0], "speed": 1.5},
                                 {"position": [6.0, 2.5, -4.0], "speed": 1.5}]}
        assert (await c.put("/api/mission", json=mission)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200, fleet
        seen: list = []
        await wait_state(c, {"holding"}, 120, seen)
        metrics = (await c.get("/api/metrics")).json()
        events = kinds(svc.runtime)
    waits = [m["message"] for m in seen if m["state"] == "preparing"]
    assert any("local frame origin" in w for w in waits), waits
    assert not any(k == "error" for k, _, _ in events), events      # no task died
    assert metrics["solve_ms"]["median"] is not None and metrics["collisions"] == 0, metrics
    flying = [m for m in seen if m["state"] == "flying" and m["progress"] > 0]
    assert flying and all(m["controlled"] == [1, 2] for m in flying)


async def test_link_loss_loiter_then_link_back_reengaged_and_rejoined(tmp_path: Path):
    """A PX4 vehicle's link drops mid-flight: the offboard stream stops, it falls back to
    AUTO.LOITER, the others fly on around it; once its link is back it is re-engaged (stream,
    then OFFBOARD) and flies back into its slot."""
    # Real time: at 2x a loaded machine skipped control ticks (the event loop hosts the stubs
    # too) while vehicle 4 rejoined, and the fleet came within 0.78 m of it.
    cfg = ServiceConfig(time_scale=1.0, record_dir=tmp_path, altitude_m=5.0,
                        heartbeat_timeout_s=2.0)
    async with running_service(cfg, count=4) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        await wait_positions(c, 4)
        mission = {"type": "waypoints", "altitude_m": 5.0, "formation": {"spacing_m": 3.0},
                   "waypoints": [{"position": [2.0, 7.5, -5.0], "speed": 1.0},
                                 {"position": [30.0, 7.5, -5.0], "speed": 1.0}]}
        assert (await c.put("/api/mission", json=mission)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200
        await wait_state(c, {"flying"}, 90)
        await svc.fleet.wait_until(lambda: svc.runtime.mission.progress() > 0.0, 120.0)
        svc.fleet.set_link(3, up=False)                  # vehicle 4
        seen: list = []

        async def released() -> bool:
            m = (await c.get("/api/mission")).json()
            seen.append(m)
            return "4" in m["released"]

        deadline = time.monotonic() + 30
        while not await released():
            assert time.monotonic() < deadline, seen[-1]
            await asyncio.sleep(0.1)
        await svc.fleet.sleep(3.0)                        # PX4's offboard loss: AUTO.LOITER
        assert svc.fleet.vehicles[3].state.mode == "AUTO.LOITER"
        assert (await c.get("/api/mission")).json()["controlled"] == [1, 2, 3]
        svc.fleet.set_link(3, up=True)
        final = await wait_state(c, {"holding"}, 150, seen)
        metrics = (await c.get("/api/metrics")).json()
        fleet = {v["id"]: v for v in (await c.get("/api/fleet")).json()["vehicles"]}
        events = kinds(svc.runtime)
    assert any(k == "vehicle_released" and v == 4 for k, v, _ in events), events
    assert any(k == "vehicle_reengaged" and v == 4 for k, v, _ in events), events
    assert final["controlled"] == [1, 2, 3, 4] and not final["released"], final
    assert fleet[4]["mode"] == "OFFBOARD"
    # The rejoin keeps 2 r_drone + the planning margin. Before, the fleet's mean formation
    # error ended it while vehicle 4 was still crossing the formation, planned with the plain
    # 0.8 m, and the honest PX4 response ate the margin (0.75-0.80 m measured); now it lasts
    # until vehicle 4 is in its slot and its pairs keep 0.3 m more (0.96-1.06 m measured).
    assert metrics["collisions"] == 0, metrics
    assert metrics["worst_separation_m"] >= SEPARATION_M, metrics
    assert metrics["formation_error_m"] <= 1.0, metrics        # back in its slot


async def test_join_from_a_wide_line_and_land_from_a_vertical_square(tmp_path: Path):
    """ArduCopters 9 m apart join a vertical square (two above two) without coming closer than
    2 r_drone + margin, then land on ground slots, nobody above anybody, scored to disarm."""
    cfg = ServiceConfig(time_scale=2.5, record_dir=tmp_path, altitude_m=6.0)
    square = [[0.0, -1.5, -1.5], [0.0, 1.5, -1.5], [0.0, -1.5, 1.5], [0.0, 1.5, 1.5]]
    async with running_service(cfg, count=4, autopilots=["ardupilot"] * 4,
                               stub_overrides={"spacing_m": 9.0}) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        await wait_positions(c, 4)
        mission = {"type": "waypoints", "altitude_m": 6.0, "end": "land",
                   "formation": {"offsets": square},
                   "waypoints": [{"position": [0.0, 13.5, -6.0], "speed": 1.0},
                                 {"position": [4.0, 13.5, -6.0], "speed": 1.0}]}
        assert (await c.put("/api/mission", json=mission)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200
        seen: list = []
        await wait_state(c, {"completed"}, 200, seen)
        metrics = (await c.get("/api/metrics")).json()
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        # The mission's own account (mission_state events): polling can miss a short stage.
        messages = [msg for k, _, msg in kinds(svc.runtime) if k == "mission_state"]
    assert any("joining the formation" in m for m in messages), messages
    assert any("spreading to ground slots" in m for m in messages), messages
    assert any("descending together" in m for m in messages), messages
    assert metrics["collisions"] == 0, metrics
    assert metrics["worst_separation_m"] >= SEPARATION_M, metrics
    ground = np.array([v["position"] for v in fleet])
    assert all(not v["armed"] for v in fleet)
    d = np.linalg.norm(ground[:, None, :2] - ground[None, :, :2], axis=2)
    assert d[np.triu_indices(4, 1)].min() >= SEPARATION_M, ground
