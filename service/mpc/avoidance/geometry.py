"""Linearised separating half-spaces shared by the polyhedral QP (Eq. 15-16)."""

from __future__ import annotations

import numpy as np

from ..obstacles import Cylinder, Obstacle, clearance, separating_halfspaces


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


def side_normal(obstacle: Obstacle, x0: np.ndarray) -> np.ndarray:
    """Horizontal unit normal "pass on the side you are on": from the obstacle's centre toward
    the drone (state x0), with the component along the drone's velocity relative to the obstacle
    removed. Used where the linearisation point lies inside the inflated obstacle (e.g. a newly
    sensed obstacle on the old plan): the closest-point normal would flip across the obstacle's
    centre along the plan and demand being in front and behind it at once."""
    if isinstance(obstacle, Cylinder):
        centre = np.array(obstacle.center)
    else:
        centre = np.mean(np.array(obstacle.vertices), axis=0)
    d = x0[:2] - centre
    v = x0[3:5] - np.array(obstacle.velocity)
    speed = float(np.linalg.norm(v))
    if speed > 1e-6:
        along = v / speed
        d = d - (d @ along) * along
        if np.linalg.norm(d) < 1e-6:  # dead ahead: pass on the left of the velocity
            d = np.array([-along[1], along[0]])
    if np.linalg.norm(d) < 1e-9:
        d = np.array([1.0, 0.0])
    out = np.zeros(3)
    out[:2] = d / np.linalg.norm(d)
    return out


def linearised_halfspaces(obstacle: Obstacle, points: np.ndarray, times: np.ndarray,
                          x0s: np.ndarray, inflated: float) -> tuple[np.ndarray, np.ndarray]:
    """The hard methods' half-spaces n^T p >= h (h without the inflation) for the points (D K, 3)
    of D drones (drone-major, K steps each, at times (D K,)) whose states now are x0s (D, 6):
    the closest-point normal (obstacle_halfspaces), except where a point lies within
    ``inflated`` (R_drone + margin) of the obstacle, where it is the drone's side_normal."""
    nrm, off = obstacle_halfspaces(obstacle, points, times)
    inside = predicted_clearance(obstacle, points, times) < inflated
    if np.any(inside):
        k = len(points) // len(x0s)
        side = np.repeat(np.stack([side_normal(obstacle, x) for x in x0s]), k, axis=0)
        nrm[inside] = side[inside]
        off[inside] = support(obstacle, side[inside], times[inside])
    return nrm, off


def support(obstacle: Obstacle, normals: np.ndarray, times: np.ndarray) -> np.ndarray:
    """max over the obstacle (predicted at times (P,)) of n^T w for horizontal normals (P, 3)."""
    shift = np.outer(times, obstacle.velocity)
    if isinstance(obstacle, Cylinder):
        c = np.array(obstacle.center)[None] + shift
        return np.asarray(np.einsum("pa,pa->p", normals[:, :2], c) + obstacle.radius)
    v = np.array(obstacle.vertices)
    return np.asarray(np.max(normals[:, :2] @ v.T, axis=1)
                      + np.einsum("pa,pa->p", normals[:, :2], shift))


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
    return np.asarray(d / norm[:, None])


def predicted_clearance(obstacle: Obstacle, points: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Signed clearance of points (P, 3) to the obstacle as predicted at times (P,)."""
    shift = np.zeros((points.shape[0], 3))
    shift[:, :2] = np.outer(times, obstacle.velocity)
    return clearance(obstacle, points - shift)
