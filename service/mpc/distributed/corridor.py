"""Inter-vehicle separation for the distributed MPC: neighbours and buffered-Voronoi half-spaces.

Every vehicle i plans alone, against the plans its neighbours j published last tick, shifted one
step and re-propagated from the current states (the *shared predictions* p_i(s), p_j(s): every
vehicle computes them from the same data, so both ends of a pair see the same numbers). For each
neighbour and step s = 1..K both vehicles build the same separating plane between the
predictions, with unit normal and midpoint

    n_ij(s) = (p_j(s) - p_i(s)) / |p_j(s) - p_i(s)|,   m_ij(s) = (p_i(s) + p_j(s)) / 2,

and each keeps its own half of the required separation d on its own side:

    i:  n_ij . x_i(s) <= n_ij . m_ij - d / 2,        j:  n_ji . x_j(s) <= n_ji . m_ji - d / 2.

Since n_ji = -n_ij and m_ji = m_ij, the second reads n_ij . x_j(s) >= n_ij . m_ij + d / 2, and
subtracting gives n_ij . (x_j(s) - x_i(s)) >= d, hence |x_j(s) - x_i(s)| >= d (|n_ij| = 1,
Cauchy-Schwarz). Nothing about the plans each vehicle then chooses is assumed: only that each
satisfies its own rows. See docs/distributed.md for the argument, its induction over ticks and its
limits (samples only; the continuous-time margin of :func:`required_separation`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from ..config import MPCConfig

__all__ = [
    "cell_neighbours",
    "neighbour_pairs",
    "neighbour_radius",
    "pair_halfspaces",
    "required_separation",
]


def required_separation(config: MPCConfig) -> float:
    """d = 2 R_drone + margin + v_max dt: the centre distance every pair keeps at the samples.

    The v_max dt term covers the time between samples: two vehicles each at most v_max fast
    close in on each other by at most 2 v_max dt / 2 = v_max dt within half a step of the nearer
    sample (each vehicle's half of it is v_max dt / 2).
    """
    ap = config.avoidance_params
    return 2.0 * ap.r_drone + ap.margin + config.limits.v_max * config.dt


def neighbour_radius(config: MPCConfig) -> float:
    """Two vehicles farther apart than 2 v_max K dt + d now cannot come within d in the horizon
    (each moves at most v_max K dt), so only pairs within this radius are neighbours."""
    return 2.0 * config.limits.v_max * config.horizon * config.dt + required_separation(config)


def neighbour_pairs(positions: np.ndarray, radius: float) -> np.ndarray:
    """Pairs (P, 2), i < j, of the positions (N, 3) closer than ``radius``: a k-d tree query,
    O(N log N + P) instead of all N (N - 1) / 2 pairs."""
    pos = np.asarray(positions, dtype=float).reshape(-1, 3)
    if pos.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.intp)
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray")
    return np.asarray(pairs, dtype=np.intp).reshape(-1, 2)


def cell_neighbours(positions: np.ndarray) -> np.ndarray:
    """Which half-spaces shape the buffered Voronoi cells of the points ``positions`` (S, N, 3):
    a boolean (S, N, N), True where j is a Delaunay neighbour of i at step s.

    The Voronoi cell of i is the intersection of its bisector half-spaces; those of vehicles
    that are not its Delaunay neighbours contain the cell (they are redundant). The buffered cell
    is the cell eroded by d / 2 (each half-space moved inward by d / 2) and erosion keeps that:
    if H_j contains the intersection C of the others, H_j eroded contains C eroded, which is the
    intersection of the others eroded. So a vehicle's rows against its Delaunay neighbours alone
    admit exactly the positions all its rows admit, and the pairwise argument of the module
    docstring holds as it is. A step whose triangulation is degenerate - all points in one plane
    (then the 2-D triangulation of the horizontal plane is the exact one, the cells being prisms),
    fewer than five points, coincident points, or a Qhull error - keeps every row (all True).
    """
    pos = np.asarray(positions, dtype=float)
    s_n, n = pos.shape[:2]
    out = np.ones((s_n, n, n), dtype=bool)
    if n < 5:
        return out
    for s in range(s_n):
        p = pos[s]
        try:
            flat = np.ptp(p[:, 2]) < 1e-9
            tri = Delaunay(p[:, :2] if flat else p)
        except (QhullError, ValueError):
            continue
        if len(tri.coplanar):  # a point that is no vertex (coincident): keep everything
            continue
        indptr, indices = tri.vertex_neighbor_vertices
        adj = np.zeros((n, n), dtype=bool)
        adj[np.repeat(np.arange(n), np.diff(indptr)), indices] = True
        out[s] = adj | adj.T
    return out


def pair_halfspaces(own: np.ndarray, other: np.ndarray, separation: float, *,
                    own_first: bool | np.ndarray = True,
                    fallback: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle i's half of the buffered-Voronoi corridor against its neighbours.

    ``own`` and ``other`` are the shared predicted positions of i and of the neighbour, (S, 3)
    (several neighbours stacked along S are fine). Returns unit normals n (S, 3) from i toward
    the neighbour and offsets h (S,) of the rows n . x_i <= h with
    h = n . (p_i + p_j) / 2 - separation / 2.

    Both ends must get exactly opposite normals, also where the predictions coincide: the normal
    is computed from the viewpoint of the vehicle with the lower index (``own_first``, a bool or
    one per row: i < j) and negated for the other. Where the predictions coincide it is
    ``fallback`` (S, 3) from the lower to the higher index (e.g. the difference of the current
    positions), and the +x axis where that vanishes too.
    """
    p_i = np.asarray(own, dtype=float).reshape(-1, 3)
    p_j = np.asarray(other, dtype=float).reshape(-1, 3)
    first = np.broadcast_to(np.asarray(own_first, dtype=bool), p_i.shape[:1])[:, None]
    d = np.where(first, p_j - p_i, p_i - p_j)  # lower index -> higher index
    norm = np.sqrt(np.einsum("sa,sa->s", d, d))
    bad = norm < 1e-9
    if np.any(bad):
        fb = np.zeros_like(d) if fallback is None else np.asarray(fallback, dtype=float)
        d = np.where(bad[:, None], np.broadcast_to(fb.reshape(-1, 3), d.shape), d)
        norm = np.sqrt(np.einsum("sa,sa->s", d, d))
        still = norm < 1e-9
        d[still] = np.array([1.0, 0.0, 0.0])
        norm[still] = 1.0
    n = np.where(first, 1.0, -1.0) * d / norm[:, None]
    h = np.einsum("sa,sa->s", n, 0.5 * (p_i + p_j)) - 0.5 * separation
    return n, h
