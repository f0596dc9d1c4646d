"""Engines of the distributed MPC outside the core (service.engines): the process engine gives
the local engine's outcome, reports a failing worker by name and leaves no process behind."""

import asyncio
import dataclasses
import multiprocessing

import numpy as np
import pytest
from engine_doubles import WrappedEngine
from solve_requests import SQUARE, request

from service.control.solver import SolverWorker, solver_factory
from service.engines import EngineError, ProcessEngine, engine_factory
from service.mpc import MPCConfig
from service.mpc.distributed import AgentTick, DistributedMPC
from service.scenario import load_scenario
from service.simulation import make_controller, simulate


@pytest.fixture(scope="module")
def short_case2():
    return load_scenario("case2", duration_s=3.0)


def test_process_engine_reproduces_the_local_engine(short_case2) -> None:
    local = simulate(short_case2, controller=make_controller(short_case2, "distributed"))
    before = set(multiprocessing.active_children())
    ctrl = make_controller(short_case2, "distributed", engine="process", workers=2)
    try:
        assert isinstance(ctrl.engine, ProcessEngine) and ctrl.engine.workers == 2
        remote = simulate(short_case2, controller=ctrl)
        procs = [p for p in multiprocessing.active_children() if p not in before]
        assert sorted(p.name for p in procs) == ["mpc-worker-0", "mpc-worker-1"]
    finally:
        ctrl.close()
    assert "(process)" in remote.statuses[0]
    np.testing.assert_allclose(remote.inputs, local.inputs, atol=1e-12)
    assert remote.metrics["collisions"] == local.metrics["collisions"] == 0
    assert not any(p.is_alive() for p in procs)
    ctrl.close()  # idempotent


def test_a_failing_worker_is_named_and_lives_on(short_case2) -> None:
    ctrl = DistributedMPC(short_case2.mpc, short_case2.formation,
                          engine=engine_factory("process", workers=2))
    try:
        bad = AgentTick(index=2, x0=np.zeros(5), u_prev=np.zeros(3), xd=np.zeros((3, 6)),
                        guess_u=np.zeros((1, 3)), guess_x=np.zeros((3, 6)), separation=1.0)
        with pytest.raises(EngineError, match="worker 0: ValueError"):
            ctrl.engine.solve([bad])
        ctrl.reset()  # the worker still answers
    finally:
        ctrl.close()


def test_unknown_engine_and_bad_worker_count() -> None:
    with pytest.raises(ValueError, match="known: local, process, ray"):
        engine_factory("carrier-pigeon")
    with pytest.raises(ValueError, match="workers"):
        ProcessEngine(lambda i: None, 4, workers=0)




def test_join_stages_and_speed_limits_fly_the_same_worker_processes() -> None:
    """Each join stage flies other offsets at the join's speed limit, the mission another limit:
    the distributed controller prepared once serves them all, on the same workers."""
    worker = SolverWorker(solver_factory("distributed", "process", workers=2))
    cruise = MPCConfig()
    join = dataclasses.replace(cruise, limits=dataclasses.replace(cruise.limits, v_max=1.0))
    before = set(multiprocessing.active_children())

    async def fly() -> list[object]:
        assert await worker.prepare(request(SQUARE, join), 10.0) is None
        assert await worker.prepare(request(SQUARE, cruise), 10.0) is None
        ctrl = worker.solver
        assert isinstance(ctrl, DistributedMPC) and isinstance(ctrl.engine, ProcessEngine)
        pids = [p.pid for p in multiprocessing.active_children() if p not in before]
        speeds = []
        for stage in (1.0, 1.2, 1.4, 1.6):  # the join's stages
            out = await worker.solve(request(stage * SQUARE, join), 10.0)
            assert out is not None and out.result is not None and not out.rebuilt
            speeds.append(np.abs(out.result.x[..., 3:]).max())
        out = await worker.solve(request(SQUARE, cruise), 10.0)  # the mission
        assert out is not None and out.result is not None and not out.rebuilt
        assert worker.solver is ctrl
        assert max(speeds) <= 1.0 + 1e-6  # the join's limit reached the workers' problems
        now = [p.pid for p in multiprocessing.active_children() if p not in before]
        assert sorted(now) == sorted(pids) and len(pids) == 2
        return [p for p in multiprocessing.active_children() if p not in before]

    try:
        procs = asyncio.run(fly())
    finally:
        worker.close()
    assert worker.rebuilds == 1
    for p in procs:
        p.join(10.0)
    assert not any(p.is_alive() for p in procs)


def test_a_batch_on_the_wire_carries_each_neighbours_positions_once() -> None:
    """The process and ray engines send a neighbour's predicted positions once per batch, not
    once per vehicle naming it; the worker gets exactly the ticks the coordinator made."""
    import pickle

    from service.engines import _pack, _unpack

    seen: list[list[AgentTick]] = []

    class Recording(WrappedEngine):
        name = "recording"

        def solve(self, ticks):
            seen.append(list(ticks))
            return self.inner.solve(ticks)

    scenario = load_scenario("forest", duration_s=0.5)
    simulate(scenario, controller=DistributedMPC(scenario.mpc, scenario.formation,
                                                 engine=Recording))
    ticks = seen[-1]
    every = {t.index: t for t in ticks}
    batch = [t for t in ticks if t.index % 2 == 0]
    assert sum(len(t.neighbours) for t in batch) > len(batch)
    back = _unpack(pickle.loads(pickle.dumps(_pack(batch, every))))
    for sent, got in zip(batch, back, strict=True):
        assert got.neighbours == sent.neighbours
        np.testing.assert_array_equal(got.neighbour_x, sent.neighbour_x)
        np.testing.assert_array_equal(got.neighbour_n, sent.neighbour_n)
    assert len(pickle.dumps(_pack(batch, every))) < 0.8 * len(pickle.dumps(batch))
    # A tick whose neighbour_x is not the neighbours' own predictions travels as it is.
    odd = dataclasses.replace(batch[0], neighbour_x=batch[0].neighbour_x + 1.0)
    (got,) = _unpack(_pack([odd], every))
    np.testing.assert_array_equal(got.neighbour_x, odd.neighbour_x)
