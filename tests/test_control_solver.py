"""The service's solver factory (service.control.solver): the ``controller`` config key picks the
centralized or the distributed MPC, and the service flies a mission with the distributed one."""

import asyncio
import time

import httpx
import pytest

from service.config import ServiceConfig, ServiceConfigError
from service.control.solver import (
    default_solver_factory,
    distributed_solver_factory,
    solver_factory,
)
from service.mpc import FormationMPC
from service.mpc.distributed import DistributedMPC
from service.scenario import load_scenario
from service.testing import running_service


def test_the_controller_key_picks_the_factory() -> None:
    scenario = load_scenario("case2")
    assert solver_factory("centralized") is default_solver_factory
    assert solver_factory("distributed") is distributed_solver_factory
    assert isinstance(solver_factory("centralized")(scenario.mpc, scenario.formation),
                      FormationMPC)
    assert isinstance(solver_factory("distributed")(scenario.mpc, scenario.formation),
                      DistributedMPC)
    assert ServiceConfig(controller="distributed").controller == "distributed"
    with pytest.raises(ServiceConfigError, match="'controller'"):
        ServiceConfig(controller="anarchy")


@pytest.mark.e2e
@pytest.mark.timeout(180)
async def test_service_flies_case2_with_the_distributed_controller(tmp_path) -> None:
    cfg = ServiceConfig(scenario="case2", time_scale=4.0, record_dir=tmp_path,
                        controller="distributed")
    async with running_service(cfg, count=4,
                               solver_factory=solver_factory(cfg.controller)) as svc, \
            httpx.AsyncClient(base_url=svc.base_url, timeout=10) as c:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            vs = (await c.get("/api/fleet")).json()["vehicles"]
            if len(vs) >= 4 and all(v["position"] is not None for v in vs):
                break
            await asyncio.sleep(0.1)
        r = await c.put("/api/mission", json={"type": "case2", "altitude_m": 10})
        assert r.status_code == 200, r.text
        assert (await c.post("/api/mission/start")).status_code == 200
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            m = (await c.get("/api/mission")).json()
            assert m["state"] != "aborted", m
            if m["state"] == "holding":
                break
            await asyncio.sleep(0.2)
        assert m["state"] == "holding", m
        metrics = (await c.get("/api/metrics")).json()
        assert isinstance(svc.runtime.worker._solver, DistributedMPC)
    assert metrics["collisions"] == 0, metrics
    assert metrics["worst_clearance_m"] >= metrics["safety"]["clearance_m"], metrics
