"""The ray engine (service.engines.RayEngine) on a local Ray instance (ray.init(num_cpus=2)):
it flies the local engine's plans, counts the bytes it sends, names a failing actor and stops
its actors on close. Skipped only where ray is not installed and CI is unset: CI installs the
``cluster`` extra, so there a missing ray fails the run."""

import os
import time

import numpy as np
import pytest

from service.engines import EngineError, RayEngine, engine_factory, ray_available
from service.mpc.distributed import AgentTick, DistributedMPC
from service.scenario import load_scenario
from service.simulation import make_controller, simulate

if not ray_available():
    if os.environ.get("CI"):
        pytest.fail("ray is not installed but CI is set: install '.[test,cluster]'",
                    pytrace=False)
    pytest.skip("ray is not installed (pip install -e '.[cluster]')", allow_module_level=True)


@pytest.fixture(scope="module")
def ray_local():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def short_case2():
    return load_scenario("case2", duration_s=2.0)


def test_ray_engine_reproduces_the_local_engine(ray_local, short_case2) -> None:
    local = simulate(short_case2, controller=make_controller(short_case2, "distributed"))
    ctrl = make_controller(short_case2, "distributed", engine="ray", workers=2)
    try:
        assert isinstance(ctrl.engine, RayEngine) and ctrl.engine.workers == 2
        remote = simulate(short_case2, controller=ctrl)
        engine = ctrl.engine
        assert engine.ticks > 0 and engine.bytes_sent > 0 and engine.bytes_received > 0
        actors = engine.actors
    finally:
        ctrl.close()
    assert "(ray)" in remote.statuses[0]
    np.testing.assert_allclose(remote.inputs, local.inputs, atol=1e-12)
    assert remote.metrics["collisions"] == local.metrics["collisions"] == 0
    rms = "formation_error_rms_m"
    assert remote.metrics[rms] == pytest.approx(local.metrics[rms])
    assert engine.workers == 0
    assert all(_stopped(ray_local, a) for a in actors)
    ctrl.close()  # idempotent


def _stopped(ray, actor, timeout_s: float = 60.0) -> bool:
    """True once ``actor`` answers as dead (ray.kill takes effect asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            ray.get(actor.ready.remote(), timeout=10)
        except ray.exceptions.RayActorError:
            return True
        except ray.exceptions.GetTimeoutError:
            pass
        time.sleep(0.2)
    return False


def test_a_failing_actor_is_named_and_lives_on(ray_local, short_case2) -> None:
    ctrl = DistributedMPC(short_case2.mpc, short_case2.formation,
                          engine=engine_factory("ray", workers=2))
    try:
        bad = AgentTick(index=2, x0=np.zeros(5), u_prev=np.zeros(3), xd=np.zeros((3, 6)),
                        guess_u=np.zeros((1, 3)), guess_x=np.zeros((3, 6)), separation=1.0)
        with pytest.raises(EngineError, match=r"ray engine: .*ValueError"):
            ctrl.engine.solve([bad])
        ctrl.reset()  # the actor still answers
    finally:
        ctrl.close()


def test_more_workers_than_the_cluster_has_cpus_is_refused(ray_local) -> None:
    with pytest.raises(EngineError, match="need 3 CPUs, the Ray cluster has 2"):
        RayEngine(lambda i: None, 4, workers=3)
