"""Dual-mode terminal cost (Eq. 17-19): Lyapunov P equals the Riccati P; the cost decreases."""

import numpy as np
import pytest
import scipy.linalg

from service.mpc import FormationMPC, FormationSpec, Limits, MPCConfig, Weights, double_integrator
from service.mpc.avoidance import polyhedral
from service.mpc.terminal import lqr_gain, lyapunov_terminal, stage_weights, terminal_weight

#: Relative tolerance between the Lyapunov (Eq. 18) and the DARE solution.
P_RTOL = 1e-8


@pytest.mark.parametrize("dt", [0.1, 1.0])
@pytest.mark.parametrize("weights", [Weights(), Weights(q_pos=3.0, q_vel=0.5, r=0.02)])
def test_lyapunov_terminal_equals_dare(dt, weights):
    a, b = double_integrator(dt)
    q, r = stage_weights(weights)
    k, p = lyapunov_terminal(a, b, q, r)
    p_dare = scipy.linalg.solve_discrete_are(a, b, q, r)
    np.testing.assert_allclose(p, p_dare, rtol=P_RTOL, atol=P_RTOL * np.max(np.abs(p_dare)))
    # Eq. 18 residual and closed-loop stability.
    acl = a + b @ k
    np.testing.assert_allclose(p - acl.T @ p @ acl, q + k.T @ r @ k, atol=1e-8)
    assert np.max(np.abs(np.linalg.eigvals(acl))) < 1.0
    np.testing.assert_allclose(k, lqr_gain(a, b, q, r))


def test_qn_terminal_is_scaled_q():
    a, b = double_integrator(0.1)
    w = Weights(terminal="qn", qn_scale=7.0)
    q, _ = stage_weights(w)
    np.testing.assert_allclose(terminal_weight(a, b, w), 7.0 * q)


@pytest.mark.parametrize("method", ["polyhedral", "explicit"])
def test_optimal_cost_decreases_along_closed_loop(method, monkeypatch):
    """Eq. 19: V(x_{k+1}) - V(x_k) <= -(e_k^T Q e_k + u_k^T R u_k) + tol (error coordinates).

    C = K so that the Eq. 20 candidate (shifted plan plus the LQR input at the end) is in the
    problem; bounds are wide so the candidate is feasible; the loop uses the exact model. Eq. 19
    holds for the optimum: OSQP is run to a tight tolerance here (in flight it stops at
    polyhedral.OSQP_EPS_ABS / OSQP_EPS_REL, whose suboptimality is of the order of ``tol``).
    """
    monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "eps_abs", 1e-6)
    monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "eps_rel", 1e-6)
    k_h = 12
    cfg = MPCConfig(horizon=k_h, control_horizon=k_h, avoidance=method,
                    limits=Limits(a_max=50.0, v_max=50.0, jerk_max=5000.0))
    offsets = np.array([[0.0, 2.0, 0.0], [0.0, -2.0, 0.0]])
    mpc = FormationMPC(cfg, FormationSpec(offsets=offsets))
    target = np.array([5.0, 0.0, -10.0])
    ref_pos = np.tile(target, (k_h + 1, 1))
    ref_vel = np.zeros((k_h + 1, 3))
    x = np.zeros((2, 6))
    x[:, :3] = target + offsets + np.array([[-1.0, 0.5, 0.3], [0.8, -0.4, -0.2]])
    x[:, 3:] = [[0.3, 0.0, 0.0], [-0.2, 0.1, 0.0]]
    q, r = stage_weights(cfg.weights)
    xd = target + offsets
    u_prev = np.zeros((2, 3))
    prev = None
    first = None
    checked = 0
    for _ in range(15):
        res = mpc.solve(x, u_prev, ref_pos, ref_vel)
        assert res.success, res.status
        first = res.cost if first is None else first
        if prev is not None:
            e_prev = prev.x[0].copy()
            e_prev[:, :3] -= xd
            stage = float(np.einsum("ni,ij,nj->", e_prev, q, e_prev)
                          + np.einsum("ni,ij,nj->", prev.u[0], r, prev.u[0]))
            tol = 1e-3 * max(1.0, prev.cost)
            assert res.cost - prev.cost <= -stage + tol, (res.cost, prev.cost, stage)
            checked += 1
        prev = res
        u_prev = res.first_input()
        x = res.x[1].copy()  # exact model: the plant is the prediction
    assert checked == 14
    assert prev.cost < 0.5 * first  # heading for the formation point
