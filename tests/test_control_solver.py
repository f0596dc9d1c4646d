"""SolverWorker and the service's solver factory (service.control.solver): the solve budget inside
the tick deadline, warm-up on a build, no rebuild for new offsets of the same fleet; the
``controller`` config key picks the centralized or the distributed MPC, and the service flies a
mission with the distributed one."""

import asyncio
import dataclasses
import math
import time
from typing import ClassVar

import httpx
import numpy as np
import pytest
from solve_requests import SQUARE, request

from service.config import ServiceConfig, ServiceConfigError
from service.control.solver import (
    SOLVE_SHARE,
    SolverWorker,
    default_solver_factory,
    distributed_solver_factory,
    solve_budget,
    solve_options,
    solver_factory,
    takes_option,
)
from service.mpc import FormationMPC, FormationSpec, MPCConfig
from service.mpc.distributed import DistributedMPC
from service.scenario import load_scenario
from service.testing import running_service


def test_budget_fits_the_deadline_unless_the_config_sets_one() -> None:
    cfg = MPCConfig()
    assert solve_budget(cfg, 0.08).time_budget_s == min(cfg.solve_budget_s, SOLVE_SHARE * 0.08)
    assert solve_budget(cfg, 0.02).time_budget_s == SOLVE_SHARE * 0.02
    own = MPCConfig(time_budget_s=0.5)
    assert solve_budget(own, 0.02) is own
    assert solve_budget(cfg, math.inf) is cfg


class Recording(FormationMPC):
    made: ClassVar[list["Recording"]] = []

    def __init__(self, config: MPCConfig, formation: FormationSpec) -> None:
        super().__init__(config, formation)
        self.warmed = 0
        Recording.made.append(self)

    def warm_up(self, *args, **kwargs):
        self.warmed += 1
        return super().warm_up(*args, **kwargs)




def test_a_build_warms_up_and_new_offsets_reuse_the_solver() -> None:
    Recording.made = []
    worker = SolverWorker(Recording)
    cfg = MPCConfig()

    async def fly() -> None:
        assert await worker.prepare(request(SQUARE, cfg), 10.0) is None
        first = await worker.solve(request(SQUARE, cfg), 10.0)
        assert first is not None and first.result is not None and not first.rebuilt
        wider = await worker.solve(request(2.0 * SQUARE, cfg), 10.0)
        assert wider is not None and wider.result is not None and not wider.rebuilt
        other = await worker.solve(request(SQUARE, MPCConfig(horizon=15, control_horizon=5)),
                                   10.0)
        assert other is not None and other.rebuilt

    try:
        asyncio.run(fly())
    finally:
        worker.close()
    assert worker.rebuilds == 2
    assert [m.warmed for m in Recording.made] == [1, 1]
    # The first solver got a budget inside the 10 s deadline: the configuration's own 50 ms.
    assert Recording.made[0].config.time_budget_s == cfg.solve_budget_s


def test_switch_builds_off_the_solver_thread_and_swaps_between_solves() -> None:
    Recording.made = []
    worker = SolverWorker(default_solver_factory)
    cfg = MPCConfig()
    closed: list[object] = []

    class Closing(Recording):
        def close(self) -> None:
            closed.append(self)

    async def fly() -> None:
        await worker.switch(Closing)  # nothing built yet: only the factory changes
        assert Recording.made == []
        first = await worker.solve(request(SQUARE, cfg), 10.0)
        assert first is not None and first.rebuilt and isinstance(worker.solver, Closing)
        old = worker.solver
        await worker.switch(Recording)  # built and warmed up for the last request, then swapped
        assert type(worker.solver) is Recording and worker.solver.warmed == 1
        assert closed == [old]
        again = await worker.solve(request(SQUARE, cfg), 10.0)
        assert again is not None and again.result is not None and not again.rebuilt

        def broken(config: MPCConfig, formation: FormationSpec) -> FormationMPC:
            raise ValueError("no such controller")

        kept = worker.solver
        with pytest.raises(ValueError, match="no such controller"):
            await worker.switch(broken)
        assert worker.solver is kept  # a failed build swaps nothing

    try:
        asyncio.run(fly())
    finally:
        worker.close()


def test_the_controller_key_picks_the_factory() -> None:
    scenario = load_scenario("case2")
    assert solver_factory("centralized") is default_solver_factory
    assert solver_factory("distributed") is distributed_solver_factory
    assert isinstance(solver_factory("centralized")(scenario.mpc, scenario.formation),
                      FormationMPC)
    assert isinstance(solver_factory("distributed")(scenario.mpc, scenario.formation),
                      DistributedMPC)
    on_process = solver_factory("distributed", "process", 2)(scenario.mpc, scenario.formation)
    try:
        assert on_process.engine_name == "process"
    finally:
        on_process.close()
    assert ServiceConfig(controller="distributed").controller == "distributed"
    with pytest.raises(ServiceConfigError, match="'controller'"):
        ServiceConfig(controller="anarchy")


@pytest.mark.e2e
@pytest.mark.timeout(180)
async def test_service_flies_case2_with_the_distributed_controller(tmp_path) -> None:
    # Time scale 2: at 4 the loaded 2-core machine skips ticks, which no controller survives.
    cfg = ServiceConfig(scenario="case2", time_scale=2.0, record_dir=tmp_path,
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
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline:
            m = (await c.get("/api/mission")).json()
            assert m["state"] != "aborted", m
            if m["state"] == "holding":
                break
            await asyncio.sleep(0.2)
        assert m["state"] == "holding", m
        metrics = (await c.get("/api/metrics")).json()
        assert isinstance(svc.runtime.worker.solver, DistributedMPC)
    assert metrics["collisions"] == 0, metrics
    assert metrics["worst_clearance_m"] >= metrics["safety"]["clearance_m"], metrics


def test_solvers_of_other_configurations_stay_built_and_forget_their_old_plan() -> None:
    Recording.made = []
    worker = SolverWorker(Recording)
    cruise, join = MPCConfig(), MPCConfig(limits=dataclasses.replace(MPCConfig().limits,
                                                                       v_max=1.0))

    async def fly() -> list[bool]:
        rebuilt = []
        for cfg, offsets in ((cruise, SQUARE), (join, SQUARE), (cruise, 2.0 * SQUARE),
                             (join, SQUARE)):
            out = await worker.solve(request(offsets, cfg), 10.0)
            assert out is not None and out.result is not None
            rebuilt.append(out.rebuilt)
        return rebuilt

    try:
        assert asyncio.run(fly()) == [True, True, False, False]
    finally:
        worker.close()
    assert worker.rebuilds == 2
    cruise_solver = Recording.made[0]
    assert cruise_solver.formation.offsets[0, 0] == 3.0     # taken up with the new offsets


def test_the_heading_and_the_pair_growth_reach_the_solvers_that_take_them() -> None:
    class Plain:
        def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None):
            raise AssertionError("not called")

        def reset(self) -> None: ...

    class Forwarding(Plain):
        def solve(self, x0, *args, **kwargs):
            raise AssertionError("not called")

    cfg = MPCConfig(horizon=4, control_horizon=2)
    req = dataclasses.replace(request(SQUARE, cfg), rotations=np.tile(np.eye(3), (5, 1, 1)),
                              pair_grow=np.full(4, 0.1))
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    assert set(solve_options(mpc, req)) == {"rotations", "pair_grow"}
    assert solve_options(Plain(), req) == {} and solve_options(Forwarding(), req) == {}
    assert takes_option(DistributedMPC(cfg, FormationSpec(offsets=SQUARE)), "rotations")
    assert solve_options(mpc, request(SQUARE, cfg)) == {}         # none given: none passed
