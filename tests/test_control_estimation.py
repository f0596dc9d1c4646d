"""service.control.estimation: the velocity from the fixes' motion against a known truth."""

import numpy as np
import pytest

from service.control.estimation import EstimatorParams, StateEstimator
from service.control.prediction import ResponseModel

DT = 0.1          # one fix per control tick
TAU, SIGMA = 0.8, 0.2     # PX4's reported-velocity error in the honest stub


def reported_error(n: int, seed: int) -> np.ndarray:
    """A Gauss-Markov error (RMS SIGMA, correlation time TAU) per axis, like the stub's."""
    rng = np.random.default_rng(seed)
    phi = np.exp(-DT / TAU)
    e = np.zeros((n, 3))
    for k in range(1, n):
        e[k] = phi * e[k - 1] + np.sqrt(1.0 - phi * phi) * SIGMA * rng.standard_normal(3)
    return e


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def test_a_noisy_reported_velocity_is_trusted_less_than_the_positions() -> None:
    """A manoeuvring vehicle whose commands are known: the estimate's error is well under half
    the reported velocity's."""
    n = 600
    err = reported_error(n, 1)
    est = StateEstimator()
    p, v = np.zeros(3), np.zeros(3)
    commands = []
    out = []
    for k in range(n):
        t = k * DT
        u = np.array([np.sin(0.5 * t), np.cos(0.3 * t), 0.2 * np.sin(t)])
        commands.append((t, u))
        for _ in range(10):                    # the truth, integrated finer than the fixes
            v = v + u * DT / 10
            p = p + v * DT / 10
        x = est.update(1, t + DT, p, v + err[k], commands[-20:], 0.0)
        out.append((x[3:] - v, err[k]))
    est_err = np.array([o[0] for o in out[30:]])
    raw_err = np.array([o[1] for o in out[30:]])
    assert rms(raw_err) > 0.15
    assert rms(est_err) < 0.45 * rms(raw_err)


def test_no_lag_on_a_constant_acceleration_nobody_commanded() -> None:
    """Wind or drift: an acceleration the commands do not explain is picked up, the estimate
    is unbiased once settled (mean error below 0.03 m/s per axis) and never far off."""
    n = 400
    acc = np.array([0.5, -0.3, 0.1])
    err = reported_error(n, 2)
    est = StateEstimator()
    errors = []
    for k in range(n):
        t = k * DT
        x = est.update(7, t, 0.5 * acc * t * t, acc * t + err[k])
        errors.append(x[3:] - acc * t)
    settled = np.array(errors[50:])             # after 5 s
    assert np.all(np.abs(settled.mean(axis=0)) < 0.03)
    assert rms(settled) < 0.12
    assert np.max(np.abs(settled)) < 0.35


def test_drag_in_the_model_is_followed() -> None:
    """A vehicle flying against linear drag (the model not inverted): unbiased too."""
    n = 400
    model = ResponseModel(gain=1.0, drag=1.0)
    est = StateEstimator()
    p, v = np.zeros(3), np.zeros(3)
    u = np.array([1.0, 0.5, 0.0])
    errors = []
    for k in range(n):
        t = k * DT
        for _ in range(10):
            v = v + (u - v) * DT / 10
            p = p + v * DT / 10
        x = est.update(3, t + DT, p, v, [(0.0, u)] if k == 0 else [(t - 0.2, u), (t, u)], 0.0,
                       model)
        errors.append(x[3:] - v)
    assert np.all(np.abs(np.array(errors[30:])).max(axis=0) < 0.05)


def test_the_same_fix_twice_is_filtered_once_and_a_gap_starts_again() -> None:
    est = StateEstimator()
    est.update(1, 0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    first = est.update(1, 0.1, (0.1, 0.0, 0.0), (1.0, 0.0, 0.0))
    again = est.update(1, 0.1 + 1e-3, (0.1, 0.0, 0.0), (1.0, 0.0, 0.0))
    np.testing.assert_array_equal(first, again)
    # After a long silence the fix is taken as it is (its velocity included).
    restarted = est.update(1, 5.0, (9.0, 0.0, 0.0), (0.3, 0.2, 0.0))
    np.testing.assert_allclose(restarted, [9.0, 0.0, 0.0, 0.3, 0.2, 0.0])
    est.forget(1)
    np.testing.assert_allclose(est.update(1, 5.1, (9.0, 0.0, 0.0), (0.5, 0.0, 0.0))[3:],
                               [0.5, 0.0, 0.0])


def test_bad_parameters_name_the_field() -> None:
    with pytest.raises(ValueError, match="velocity_error_tau_s"):
        EstimatorParams(velocity_error_tau_s=0.0)


def test_vehicles_with_nearly_equal_models_share_the_cached_matrices(monkeypatch) -> None:
    # Every vehicle identifies its own model; models within MODEL_RESOLUTION of each other
    # must not each pay the two matrix exponentials (64 vehicles missed on nearly every fix).
    import service.control.estimation as estimation

    calls = []
    exact = estimation._discrete
    monkeypatch.setattr(estimation, "_discrete", lambda h, p, m: calls.append(m) or exact(h, p, m))
    est = StateEstimator()
    commands = [(0.0, (0.5, 0.0, 0.0))]
    for i in range(64):
        model = ResponseModel(gain=1.0 + 5e-5 * i, drag=0.8 - 5e-5 * i)
        est.update(i, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), commands, 0.0, model)
        est.update(i, 0.05, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), commands, 0.0, model)
    assert len(calls) == 1
    assert calls[0].gain == pytest.approx(1.0) and calls[0].drag == pytest.approx(0.8)
    # A model that differs by more than the resolution gets its own matrices.
    other = ResponseModel(gain=1.2, drag=0.8)
    est.update(99, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), commands, 0.0, other)
    est.update(99, 0.05, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), commands, 0.0, other)
    assert len(calls) == 2 and calls[1].gain == pytest.approx(1.2)
