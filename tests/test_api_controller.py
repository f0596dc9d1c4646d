"""/api/controller's controller kind and engine (service/api/controller.py): shown, validated
(422 naming the field) and switched at run time - before a flight and in one, between ticks."""

import asyncio
import time

import httpx
import pytest

from service.config import ServiceConfig
from service.testing import running_service


def field_of(response) -> list:
    return [tuple(e["loc"]) for e in response.json()["detail"]]


async def test_controller_and_engine_shown_validated_and_switched(tmp_path, idle_link):
    cfg = ServiceConfig(links=(idle_link,), scenario="case2",
                        record_dir=tmp_path)
    async with running_service(cfg, count=0) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        ctl = (await c.get("/api/controller")).json()
        assert ctl["controller"] == "centralized" and ctl["engine"] == "local"
        assert ctl["controllers"] == ["centralized", "distributed"]
        assert {"local", "process"} <= set(ctl["engines"])
        r = await c.put("/api/controller", json={"controller": "magic"})
        assert r.status_code == 422 and field_of(r) == [("body", "controller")]
        r = await c.put("/api/controller", json={"engine": "carrier-pigeon"})
        assert r.status_code == 422 and field_of(r) == [("body", "engine")]
        r = await c.put("/api/controller", json={"controller": "distributed",
                                                 "avoidance": "explicit"})
        assert r.status_code == 422 and "controller" in r.text and "polyhedral" in r.text
        r = await c.put("/api/controller", json={"engines": ["warp"]})
        assert r.status_code == 422 and "read-only" in r.text
        assert (await c.get("/api/controller")).json()["avoidance"] == "polyhedral"  # untouched
        r = await c.put("/api/controller", json={"controller": "distributed"})
        assert r.status_code == 200, r.text
        assert (r.json()["controller"], r.json()["engine"]) == ("distributed", "local")
        again = (await c.get("/api/controller")).json()
        assert again["controller"] == "distributed"
        assert (await c.put("/api/controller", json=again)).status_code == 200  # GET round-trips
        assert any(e["kind"] == "controller" and "distributed" in e["message"]
                   for e in svc.runtime.recent_events)


def _ready(fleet: dict, n: int) -> bool:
    vs = fleet["vehicles"]
    return len(vs) >= n and all(v["position"] is not None for v in vs)


@pytest.mark.e2e
@pytest.mark.timeout(240)
async def test_switched_to_distributed_in_flight_between_ticks(tmp_path):
    cfg = ServiceConfig(scenario="case2", time_scale=2.0, record_dir=tmp_path)
    async with running_service(cfg, count=4) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=30) as c:
        deadline = time.monotonic() + 120
        while not _ready((await c.get("/api/fleet")).json(), 4):
            assert time.monotonic() < deadline, "fleet never ready"
            await asyncio.sleep(0.2)
        assert (await c.post("/api/mission/start")).status_code == 200
        while (await c.get("/api/mission")).json()["state"] != "flying":
            assert time.monotonic() < deadline, "never flying"
            await asyncio.sleep(0.2)
        ticks_before = (await c.get("/api/metrics")).json()["ticks"]
        r = await c.put("/api/controller", json={"controller": "distributed"})
        assert r.status_code == 200, r.text
        worker = svc.runtime.worker
        assert type(worker.solver).__name__ == "DistributedMPC"
        # The loop flies on with it: more ticks, the distributed status, the mission goes on.
        while True:
            m = (await c.get("/api/mission")).json()
            metrics = (await c.get("/api/metrics")).json()
            if metrics["ticks"] > ticks_before + 20 or m["state"] in {"holding", "completed"}:
                break
            assert m["state"] != "aborted", m
            assert time.monotonic() < deadline, metrics
            await asyncio.sleep(0.2)
        assert metrics["collisions"] == 0
        assert type(worker.solver).__name__ == "DistributedMPC"
        assert m["state"] != "aborted"
