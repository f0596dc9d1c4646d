"""Linearised separating half-spaces shared by the polyhedral QP (Eq. 15-16)."""

from __future__ import annotations

import numpy as np

from ..obstacles import Obstacle, clearance, separating_halfspaces


def obstacle_halfspaces(obstacle: Obstacle, points: np.ndarray,
                        times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces n^T p >= h for points (P, 3) against the obstacle predicted at times (P,).

    A moving obstacle at time t is the t = 0 one shifted by v t, so the point is shifted back,
    the t = 0 half-space computed, and h moved by n^T (v t).
    """
    shift = np.zeros((points.shape[0], 3))
    shift[:, :2] = np.outer(times, obstacle.velocity)
    normals, offsets = separating_halfspaces(obstacle, points - shift)
    return normals, offsets + np.einsum("pa,pa->p", normals, shift)


def pair_normals(pi: np.ndarray, pj: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit normals from drone i to drone j (P, 3); ``fallback`` (P, 3) where they coincide."""
    d = pj - pi
    norm = np.linalg.norm(d, axis=-1)
    bad = norm < 1e-6
    if np.any(bad):
        d = np.where(bad[:, None], fallback, d)
        norm = np.linalg.norm(d, axis=-1)
        still = norm < 1e-6
        d[still] = np.array([1.0, 0.0, 0.0])
        norm[still] = 1.0
    return d / norm[:, None]


def predicted_clearance(obstacle: Obstacle, points: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Signed clearance of points (P, 3) to the obstacle as predicted at times (P,)."""
    shift = np.zeros((points.shape[0], 3))
    shift[:, :2] = np.outer(times, obstacle.velocity)
    return clearance(obstacle, points - shift)
