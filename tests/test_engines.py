"""Engines of the distributed MPC outside the core (service.engines): the process engine gives
the local engine's outcome, reports a failing worker by name and leaves no process behind."""

import multiprocessing

import numpy as np
import pytest

from service.engines import EngineError, ProcessEngine, engine_factory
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
