"""Fallbacks: shifted plan, braking, and failed solves that still return a finite plan."""

import numpy as np
import pytest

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
