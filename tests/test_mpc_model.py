"""Eq. 1 fleet model: Kronecker structure, any dt, custom (A, B), shape validation."""

import numpy as np
import pytest

from service.mpc import ConfigError, FormationMPC, FormationSpec, MPCConfig, double_integrator
from service.mpc.fallback import shifted_plan
from service.mpc.model import fleet_matrices, rollout, shift_inputs, validate_model


@pytest.mark.parametrize("dt", [1.0, 0.1])
def test_double_integrator_matches_eq1(dt):
    a, b = double_integrator(dt)
    expected_a = np.eye(6)
    expected_a[:3, 3:] = dt * np.eye(3)
    expected_b = np.vstack([0.5 * dt * dt * np.eye(3), dt * np.eye(3)])
    np.testing.assert_allclose(a, expected_a, atol=0)
    np.testing.assert_allclose(b, expected_b, atol=0)
    # One step from rest with unit acceleration moves dt^2/2 and reaches speed dt.
    x1 = a @ np.zeros(6) + b @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(x1, [0.5 * dt * dt, 0, 0, dt, 0, 0])


@pytest.mark.parametrize("dt", [1.0, 0.1])
def test_fleet_model_is_kronecker_block_diagonal(dt):
    n = 3
    a, b = double_integrator(dt)
    fa, fb = fleet_matrices(n, a, b)
    assert fa.shape == (6 * n, 6 * n) and fb.shape == (6 * n, 3 * n)
    np.testing.assert_array_equal(fa, np.kron(np.eye(n), np.kron([[1, dt], [0, 1]], np.eye(3))))
    np.testing.assert_array_equal(fb, np.kron(np.eye(n), np.kron([[dt * dt / 2], [dt]], np.eye(3))))
    for i in range(n):
        for j in range(n):
            block = fa[6 * i: 6 * i + 6, 6 * j: 6 * j + 6]
            np.testing.assert_array_equal(block, a if i == j else np.zeros((6, 6)))


@pytest.mark.parametrize("bad_a, bad_b, word", [
    (np.eye(5), np.zeros((6, 3)), "A"),
    (np.eye(6), np.zeros((6, 2)), "B"),
    (np.full((6, 6), np.nan), np.zeros((6, 3)), "finite"),
])
def test_bad_model_shapes_are_rejected(bad_a, bad_b, word):
    with pytest.raises(ConfigError, match=word):
        validate_model(bad_a, bad_b)
    with pytest.raises(ConfigError, match=word):
        FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((1, 3))), model=(bad_a, bad_b))


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan")])
def test_non_positive_dt_is_rejected(dt):
    with pytest.raises(ConfigError, match="dt"):
        MPCConfig(dt=dt)
    with pytest.raises(ConfigError, match="dt"):
        double_integrator(dt)


def test_custom_model_is_used_for_the_prediction():
    """A damped double integrator (drag 0.5 1/s) replaces Eq. 1; the plan follows it exactly."""
    dt = 0.1
    a, b = double_integrator(dt)
    a = a.copy()
    a[3:, 3:] *= 1.0 - 0.5 * dt
    cfg = MPCConfig(dt=dt, horizon=10, control_horizon=5)
    mpc = FormationMPC(cfg, FormationSpec(offsets=np.zeros((1, 3))), model=(a, b))
    x0 = np.array([[0.0, 0.0, -5.0, 1.0, 0.0, 0.0]])
    ref = np.tile([2.0, 0.0, -5.0], (11, 1))
    res = mpc.solve(x0, np.zeros((1, 3)), ref, np.zeros((11, 3)))
    assert res.success, res.status
    for s in range(10):
        np.testing.assert_allclose(res.x[s + 1, 0], a @ res.x[s, 0] + b @ res.u[s, 0], atol=1e-12)


def test_paper_time_step_one_second_solves():
    cfg = MPCConfig(dt=1.0, horizon=8, control_horizon=4,
                    limits=__import__("service.mpc", fromlist=["Limits"]).Limits(jerk_max=8.0))
    mpc = FormationMPC(cfg, FormationSpec(offsets=np.zeros((1, 3))))
    x0 = np.zeros((1, 6))
    ref = np.tile([10.0, 0.0, 0.0], (9, 1))
    res = mpc.solve(x0, np.zeros((1, 3)), ref, np.zeros((9, 3)))
    assert res.success, res.status
    # Moves toward the target within the acceleration box.
    assert res.x[-1, 0, 0] > 3.0
    assert np.max(np.abs(res.u)) <= cfg.limits.a_max + 1e-9


def test_rollout_steps_the_given_model_and_shift_holds_the_last_input():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(6, 6)) * 0.3, rng.normal(size=(6, 3))
    x0, u = rng.normal(size=(2, 6)), rng.normal(size=(4, 2, 3))
    x = rollout(a, b, x0, u)
    assert x.shape == (5, 2, 6)
    np.testing.assert_array_equal(x[0], x0)
    for s in range(4):
        for i in range(2):
            np.testing.assert_allclose(x[s + 1, i], a @ x[s, i] + b @ u[s, i], rtol=1e-12)
    shifted = shift_inputs(u)
    np.testing.assert_array_equal(shifted[:3], u[1:])
    np.testing.assert_array_equal(shifted[3], u[3])


def test_a_shifted_plan_of_a_custom_model_stays_on_that_model():
    """shifted_plan re-predicts the last step with the (A, B) that made the plan, not Eq. 1."""
    dt = 0.1
    a, b = double_integrator(dt)
    a = a.copy()
    a[3:, 3:] *= 1.0 - 0.5 * dt  # linear drag 0.5 1/s
    cfg = MPCConfig(dt=dt, horizon=10, control_horizon=5)
    mpc = FormationMPC(cfg, FormationSpec(offsets=np.zeros((1, 3))), model=(a, b))
    x0 = np.array([[0.0, 0.0, -5.0, 1.0, 0.0, 0.0]])
    res = mpc.solve(x0, np.zeros((1, 3)), np.tile([2.0, 0.0, -5.0], (11, 1)), np.zeros((11, 3)))
    assert res.success, res.status
    shifted = shifted_plan(res)
    assert shifted is not None and shifted.age == 1
    np.testing.assert_allclose(shifted.x[:-1], res.x[1:], atol=1e-12)
    np.testing.assert_allclose(shifted.x[-1, 0], a @ res.x[-1, 0] + b @ res.u[-1, 0], atol=1e-12)
