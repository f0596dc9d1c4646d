"""Dual-mode terminal cost (Section III, Eq. 17-18).

The fleet model is block diagonal (I_N (x) A), and so are Q and R, so the infinite-horizon LQR
decouples: one per-vehicle gain K and terminal weight P, used as I_N (x) P.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .config import Weights
from .errors import ConfigError


def stage_weights(weights: Weights) -> tuple[np.ndarray, np.ndarray]:
    """Per-vehicle Q = diag(q_pos I3, q_vel I3) and R = r I3 of Eq. 6."""
    q = np.diag([weights.q_pos] * 3 + [weights.q_vel] * 3)
    return q, weights.r * np.eye(3)


def lqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Infinite-horizon discrete LQR gain K (u = K x) from the Riccati equation."""
    try:
        p = scipy.linalg.solve_discrete_are(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ConfigError(f"no stabilising LQR gain for this model: {exc}") from exc
    return -np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def lyapunov_terminal(a: np.ndarray, b: np.ndarray, q: np.ndarray,
                      r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, P) with P solving Eq. 18: P - (A + BK)^T P (A + BK) = Q + K^T R K.

    For the LQR gain this P equals the Riccati solution, so x^T P x is the infinite-horizon cost
    of the tail u = K x that the stability argument of Eq. 20-22 appends after the horizon.
    """
    k = lqr_gain(a, b, q, r)
    acl = a + b @ k
    if np.max(np.abs(np.linalg.eigvals(acl))) >= 1.0:
        raise ConfigError("the LQR closed loop A + BK is not stable")
    p = scipy.linalg.solve_discrete_lyapunov(acl.T, q + k.T @ r @ k)
    return k, 0.5 * (p + p.T)


def terminal_weight(a: np.ndarray, b: np.ndarray, weights: Weights) -> np.ndarray:
    """Per-vehicle terminal weight at step K: Lyapunov P ("lqr") or Q_n = qn_scale Q ("qn")."""
    q, r = stage_weights(weights)
    if weights.terminal == "qn":
        return weights.qn_scale * q
    return lyapunov_terminal(a, b, q, r)[1]
