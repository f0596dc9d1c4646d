"""Getting a fleet from where it is into a formation (and, for landing, onto ground slots)
without two vehicles meeting on the way: pure geometry, no I/O.

The plan follows Turpin, Michael and Kumar's CAPT ("Concurrent assignment and planning of
trajectories", IJRR 2014): assign vehicles to goals by least total *squared* distance (the
Hungarian method) and move everyone along straight lines, synchronised so that they all cover
the same fraction of their way at the same time. Then two vehicles are never closer than
``min(start separation, goal separation) / sqrt(2)`` at any instant. The controller cannot fly
one continuous synchronised motion, so the way is cut into stages of at most ``step_m`` each;
the fleet holds each stage's layout under the MPC (inter-vehicle constraints active, a tighter
speed limit) before the next one is given, which keeps everyone near the synchronised line.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.mpc.formation import rotations_along

JOIN_STEP_M = 1.5      # longest move of any vehicle per stage, m
JOIN_SKIP_M = 0.3      # already within this of its slot: no staged join needed


def assign(positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """``order[i]``: the goal of vehicle i, least total squared 3-D distance (CAPT)."""
    p = np.asarray(positions, float)
    g = np.asarray(goals, float)
    if p.shape != g.shape or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions and goals must both be (N, 3), got {p.shape} and {g.shape}")
    diff = p[:, None, :] - g[None, :, :]
    rows, cols = linear_sum_assignment(np.einsum("ijk,ijk->ij", diff, diff))
    order = np.empty(len(p), dtype=int)
    order[rows] = cols
    return order


def stages(start: np.ndarray, goal: np.ndarray, step_m: float = JOIN_STEP_M) -> list[np.ndarray]:
    """Layouts (each (N, 3)) along the synchronised straight lines from ``start`` to ``goal``
    (rows already assigned), each vehicle moving at most ``step_m`` from one to the next; the
    last one is ``goal``. Empty when nobody has further than ``JOIN_SKIP_M`` to go."""
    s = np.asarray(start, float)
    g = np.asarray(goal, float)
    longest = float(np.linalg.norm(g - s, axis=1).max()) if len(s) else 0.0
    if longest <= JOIN_SKIP_M:
        return []
    k = max(1, math.ceil(longest / step_m))
    return [s + (g - s) * (i / k) for i in range(1, k + 1)]


def min_separation_along(start: np.ndarray, goal: np.ndarray, samples: int = 200) -> float:
    """Closest approach of any two vehicles along the synchronised lines (for checks/tests)."""
    s = np.asarray(start, float)
    g = np.asarray(goal, float)
    if len(s) < 2:
        return math.inf
    best = math.inf
    iu = np.triu_indices(len(s), 1)
    for f in np.linspace(0.0, 1.0, samples):
        p = s + (g - s) * f
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)[iu]
        best = min(best, float(d.min()))
    return best


def ground_layout(offsets: np.ndarray, footprint_m: float, spacing_m: float) -> np.ndarray:
    """Horizontal offsets for landing: no vehicle above another.

    The formation's own horizontal footprint is kept when every pair is at least
    ``footprint_m`` apart horizontally (a horizontal formation lands as it flies); otherwise
    (a vertical square has vehicles stacked above each other) the vehicles spread to a ring
    whose neighbours are ``max(spacing_m, footprint_m)`` apart. Row order is irrelevant: the
    landing assigns vehicles to these slots by :func:`assign`.
    """
    off = np.asarray(offsets, float)
    n = len(off)
    flat = off.copy()
    flat[:, 2] = 0.0
    flat[:, :2] -= flat[:, :2].mean(axis=0)
    if n < 2:
        return flat
    d = np.linalg.norm(flat[:, None, :2] - flat[None, :, :2], axis=2)[np.triu_indices(n, 1)]
    if float(d.min()) >= footprint_m:
        return flat
    spacing = max(spacing_m, footprint_m)
    radius = spacing / (2.0 * math.sin(math.pi / n))
    angles = math.pi / 4 + 2.0 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n)], axis=1)


def body_offsets_for_descent(world: np.ndarray) -> np.ndarray:
    """Formation offsets that put the vehicles at ``world`` offsets (fleet NED) while the
    reference descends vertically.

    Eq. 3 pitches the formation with the reference velocity (that is how case2's square stands
    up while climbing); going straight down it would stand a ground layout on its edge, one
    vehicle above the other. The controller uses R(v_ref) @ offset, so the body offsets are
    R^T @ world for the rotation of a pure descent (heading 0: a new vehicle set or layout
    starts without a held heading).
    """
    rot = rotations_along(np.array([[0.0, 0.0, 1.0]]))[0]
    return np.asarray(np.asarray(world, float) @ rot)


def horizontal_separation(points: np.ndarray) -> float:
    """Smallest horizontal distance between any two of ``points`` (N, 3)."""
    p = np.asarray(points, float)
    if len(p) < 2:
        return math.inf
    d = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=2)
    return float(d[np.triu_indices(len(p), 1)].min())
