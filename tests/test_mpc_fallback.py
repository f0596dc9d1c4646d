"""Fallbacks: shifted plan, braking, and failed solves that still return a finite plan."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.mpc import (
    AVOIDANCE_METHODS,
    FormationMPC,
    FormationSpec,
    Limits,
    MPCConfig,
    braking_input,
    shifted_plan,
)


def solved(method="polyhedral", **cfg):
    config = MPCConfig(avoidance=method, **cfg)
    mpc = FormationMPC(config, FormationSpec(offsets=np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])))
    x0 = np.array([[0.0, 1.0, -5.0, 1.0, 0.0, 0.0], [0.0, -1.0, -5.0, 1.0, 0.0, 0.0]])
    k = config.horizon
    ref_pos = np.tile([4.0, 0.0, -5.0], (k + 1, 1))
    return mpc, x0, ref_pos, np.zeros((k + 1, 3))


def test_shifted_plan_advances_one_step():
    mpc, x0, rp, rv = solved()
    res = mpc.solve(x0, np.zeros((2, 3)), rp, rv)
    assert res.success
    shifted = shifted_plan(res)
    assert shifted is not None
    np.testing.assert_array_equal(shifted.u[:-1], res.u[1:])
    np.testing.assert_array_equal(shifted.u[-1], res.u[-1])
    np.testing.assert_allclose(shifted.x[0], res.x[1])
    np.testing.assert_allclose(shifted.x[:-1], res.x[1:], atol=1e-9)  # same model, same states
    assert np.all(np.isfinite(shifted.x))
    one = type(res)(**{**res.__dict__, "u": res.u[:1], "x": res.x[:2]})
    assert shifted_plan(one) is None


def test_braking_input_decelerates_within_bounds_and_never_nans():
    limits = Limits(a_max=2.0)
    x0 = np.zeros((3, 6))
    x0[:, 3:] = [[5.0, -0.05, 0.0], [0.0, 0.0, 0.0], [np.nan, 1.0, np.inf]]
    u = braking_input(x0, limits, 0.1)
    assert np.all(np.isfinite(u))
    assert np.max(np.abs(u)) <= 2.0
    np.testing.assert_allclose(u[0], [-2.0, 0.5, 0.0])  # saturated, then exact stop, no overshoot
    np.testing.assert_array_equal(u[1], 0.0)
    assert u[2, 1] == -2.0 and u[2, 0] == 0.0


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_impossible_position_box_fails_with_a_finite_plan(method):
    # The drones are at x = 0 but the box demands x <= -50 over the whole horizon.
    mpc, x0, rp, rv = solved(method, limits=Limits(p_max=(-50.0, np.inf, np.inf)), max_iter=30)
    res = mpc.solve(x0, np.zeros((2, 3)), rp, rv)
    assert not res.success
    assert "fallback: braking" in res.status
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
    assert res.u.shape == (20, 2, 3) and res.x.shape == (21, 2, 6)
    np.testing.assert_allclose(res.x[0], x0)


@pytest.mark.parametrize("method", ["explicit", "log-barrier"])  # the IPOPT methods
def test_iteration_cap_zero_fails_and_falls_back_to_the_shifted_plan(method):
    mpc, x0, rp, rv = solved(method)
    good = mpc.solve(x0, np.zeros((2, 3)), rp, rv)
    assert good.success, good.status
    capped, _, _, _ = solved(method, max_iter=0)
    res = capped.solve(good.x[1], good.first_input(), rp, rv, warm=good)
    assert not res.success
    assert "fallback" in res.status
    assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))


# ---- braking along the path: one time scaling for the whole fleet ----------------------------

def _plan(x0: np.ndarray, u: np.ndarray, dt: float = 0.1, age: int = 0):
    from service.mpc import MPCResult
    from service.mpc.model import double_integrator, rollout

    a, b = double_integrator(dt)
    x = rollout(a, b, x0, u)
    return MPCResult(True, "solved", "test", u, x, 0.0, 0.0, 0.0, 1, 0, 1, dt=dt, age=age)


def _pair_distances(p: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(p.shape[-2], 1)
    return np.linalg.norm(p[..., i, :] - p[..., j, :], axis=-1)


def _path_min(plan, lo: float, hi: float) -> float:
    """Smallest pair distance of ``plan``'s path between plan times lo and hi (steps)."""
    from service.mpc.fallback import path_point

    taus = np.linspace(lo, hi, int(400 * (hi - lo)) + 2)
    return float(min(_pair_distances(path_point(plan.x, t, plan.dt)[0]).min() for t in taus))


def test_braking_along_the_path_ends_at_rest_on_the_plans_path():
    from service.mpc.fallback import BrakingPlan, path_braking_plan, path_point

    rng = np.random.default_rng(3)
    x0 = np.zeros((3, 6))
    x0[:, :3] = [[0, 0, -5], [4, 0, -5], [0, 4, -5]]
    x0[:, 3:] = [[1.0, 0.2, 0], [-1.0, 0.1, 0], [0.0, -1.2, 0]]
    plan = _plan(x0, rng.uniform(-0.5, 0.5, (20, 3, 3)))
    brake = path_braking_plan(plan, start=1)
    assert isinstance(brake, BrakingPlan)
    assert brake.x.shape == plan.x.shape and brake.u.shape == plan.u.shape
    np.testing.assert_allclose(brake.x[0], plan.x[1], atol=1e-12)   # starts where the plan is
    np.testing.assert_array_equal(brake.x[-1, :, 3:], 0.0)           # ends at rest...
    end, _ = path_point(plan.x, 1 + 20 / 2, plan.dt)                 # ... half-way in plan time
    np.testing.assert_allclose(brake.x[-1, :, :3], end, atol=1e-12)
    # Each step's speed is the plan's at the same path point, scaled by one common rate <= 1.
    speed = np.linalg.norm(brake.x[:, :, 3:], axis=-1)
    assert np.all(np.diff(speed.max(axis=1)) <= 1e-9 + 0.5)
    # It is advanced along its own points and holds its stopping point once there.
    on = shifted_plan(brake)
    assert isinstance(on, BrakingPlan) and on.age == brake.age + 1
    np.testing.assert_array_equal(on.x[:-1], brake.x[1:])
    for _ in range(40):
        on = shifted_plan(on)
    assert isinstance(on, BrakingPlan) and on.stop_step == 0
    np.testing.assert_allclose(on.x[0, :, :3], end, atol=1e-12)
    np.testing.assert_array_equal(on.u, 0.0)


def test_braking_along_the_path_stays_within_the_solved_steps():
    from service.mpc.fallback import path_braking_plan

    x0 = np.zeros((2, 6))
    x0[:, :3] = [[0, 0, -5], [5, 0, -5]]
    x0[:, 3] = [1.0, -1.0]
    plan = _plan(x0, np.zeros((20, 2, 3)), age=16)        # 4 solved steps left
    brake = path_braking_plan(plan, start=1)
    assert brake is not None
    # 3 solved steps left from step 1: at most 6 ticks of braking, 3 steps of plan time.
    assert brake.stop_step == 6
    np.testing.assert_allclose(brake.x[-1, :, 0], [0.0 + 0.4, 5.0 - 0.4], atol=1e-9)
    assert path_braking_plan(plan, start=4) is None       # nothing solved left


def test_braking_per_axis_can_meet_where_braking_along_the_path_keeps_the_plans_distance():
    """Two drones swerving round each other: braking straight along their velocities brings
    them together; braking along their (one solve's) paths keeps the plan's separation."""
    from service.mpc.fallback import braking_plan, path_braking_plan

    dt, k = 0.1, 20
    x0 = np.zeros((2, 6))
    x0[:, :3] = [[-0.8, -0.2, -5], [0.8, 0.2, -5]]
    x0[:, 3] = [1.5, -1.5]                                 # closing, 0.4 m apart sideways
    u = np.zeros((k, 2, 3))
    u[:, 0, 1], u[:, 1, 1] = -2.0, 2.0                     # the plan swerves them apart
    plan = _plan(x0, u, dt)
    kept = _path_min(plan, 1.0, float(k))
    assert kept > 0.8
    brake = path_braking_plan(plan, start=1)
    assert brake is not None
    assert _pair_distances(brake.x[:, :, :3]).min() >= kept - 1e-9
    _, straight = braking_plan(plan.x[1], Limits(a_max=2.0), dt, k)
    assert _pair_distances(straight[:, :, :3]).min() < 0.6  # the old brake: a collision


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), k=st.integers(4, 25),
       age=st.integers(0, 10), start=st.integers(1, 3))
def test_braking_along_the_path_keeps_every_pair_as_far_apart_as_the_plan(seed, n, k, age,
                                                                          start):
    """Random plans from one solve: every step of the braking plan is the plan's positions at
    one common plan time within its solved steps, so no pair comes closer than the plan has
    it there."""
    from service.mpc.fallback import path_braking_plan

    rng = np.random.default_rng(seed)
    x0 = np.zeros((n, 6))
    x0[:, :3] = rng.uniform(-6, 6, (n, 3))
    x0[:, 3:] = rng.uniform(-2, 2, (n, 3))
    plan = _plan(x0, rng.uniform(-3, 3, (k, n, 3)), age=min(age, k - 1))
    brake = path_braking_plan(plan, start=start)
    solved = k - plan.age
    if solved - start <= 0:
        assert brake is None
        return
    assert brake is not None
    assert np.all(np.isfinite(brake.x)) and np.all(np.isfinite(brake.u))
    np.testing.assert_array_equal(brake.x[-1, :, 3:], 0.0)
    kept = _path_min(plan, float(start), float(solved))
    got = float(_pair_distances(brake.x[:, :, :3]).min())
    # The grid of _path_min can miss the exact minimum by (relative speed) x (grid step).
    assert got >= kept - 0.05


def test_path_point_is_exact_on_the_double_integrators_steps():
    from service.mpc.fallback import path_point

    rng = np.random.default_rng(7)
    x0 = np.zeros((2, 6))
    x0[:, 3:] = rng.uniform(-1, 1, (2, 3))
    u = rng.uniform(-2, 2, (5, 2, 3))
    plan = _plan(x0, u, dt=0.1)
    for tau in (0.0, 0.3, 2.5, 4.99, 5.0):
        s = min(int(tau), 4)
        h = (tau - s) * 0.1
        p = plan.x[s, :, :3] + plan.x[s, :, 3:] * h + 0.5 * u[s] * h * h
        v = plan.x[s, :, 3:] + u[s] * h
        pos, vel = path_point(plan.x, tau, 0.1)
        np.testing.assert_allclose(pos, p, atol=1e-12)
        np.testing.assert_allclose(vel, v, atol=1e-12)
