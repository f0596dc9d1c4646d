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

import math

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from ..config import MPCConfig

__all__ = [
    "REACH_TOL",
    "cell_neighbours",
    "cell_rows",
    "neighbour_pairs",
    "neighbour_radius",
    "pair_halfspaces",
    "pair_rows_binding",
    "pair_rows_reachable",
    "possibly_binding",
    "reach_box",
    "required_separation",
]

#: Rounding allowance (m) of the reach test: a row within this of binding somewhere in the
#: reachable box is kept.
REACH_TOL = 1e-6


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


def reach_box(a: np.ndarray, b: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Where a vehicle of model (A, B) can be at steps s = 1..K with every input in the box
    |u_b| <= a_max: per axis within a_max rho_a(s) of its free response [A^s x0]_pos.

    x(s) = A^s x0 + sum_{t<s} A^(s-1-t) B u_t, so |x_a(s) - [A^s x0]_a| <= sum_{m<s} sum_b
    |(A^m B)_ab| |u_b| <= a_max rho_a(s). This holds for every input sequence in the box, held
    after the control horizon or not, so for every plan a vehicle can fly (its inputs are
    projected into the box, controller.project_inputs); the jerk limit and the speed box would
    shrink the set and are not used (the speed box holds only to the solver's tolerance). For the
    double integrator rho(s) = (s dt)^2 / 2. Returns the position rows of A^s (K, 3, 6), so that
    the free response is phi @ x0, and rho (K, 3) for a_max = 1."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    phi = np.empty((k, 3, 6))
    rho = np.empty((k, 3))
    power = np.eye(6)
    impulse = b  # A^m B, m = s - 1
    total = np.zeros(3)
    for s in range(k):
        power = a @ power
        phi[s] = power[:3]
        total = total + np.abs(impulse[:3]).sum(axis=1)
        rho[s] = total
        impulse = a @ impulse
    return phi, rho


def possibly_binding(coef: np.ndarray, low: np.ndarray, centre: np.ndarray,
                     radius: np.ndarray) -> np.ndarray:
    """(R, K) bool: whether the row coef . x(s) >= low (coef (R, K, 3), low (R, K)) can bind
    anywhere in the box |x_a - centre_a| <= radius_a (centre, radius (R, K, 3); reach_box).

    Over that box min coef . x = coef . centre - sum_a |coef_a| radius_a, so a row for which
    this is >= low holds for every x in it: where the box holds every plan, the row constrains
    nothing and can be left out without changing the feasible set (docs/distributed.md)."""
    slack = np.einsum("rka,rka->rk", coef, centre) - low
    reach = np.einsum("rka,rka->rk", np.abs(coef), radius)
    return np.asarray(slack < reach + REACH_TOL)


def pair_rows_reachable(pos: np.ndarray, centre: np.ndarray, radius: np.ndarray,
                        pairs: np.ndarray, separation: float, keep_deg: float) -> np.ndarray:
    """(P, K) bool: whether the buffered-Voronoi row of pair (i, j) = ``pairs`` at step s may
    bind at either end, for any unit normal n within ``keep_deg`` of the fresh one f = (p_j -
    p_i) / D, D = |p_j - p_i| (the normals the coordinator flies: fresh, or kept while within
    that angle). A cheap test before the normals are known (pair_rows_binding is the exact one
    after); False is a proof that neither end's row can be violated by any plan.

    ``pos`` (K, N, 3) are the shared predictions at steps 1..K, ``centre`` / ``radius`` (K, N,
    3) each vehicle's reachable box (reach_box). Row i, n . x_i <= n . m - d / 2, has the slack
    n . (p_j - p_i) / 2 + n . (p_i - c_i) - d / 2 at its box centre c_i, and the box moves
    n . x_i by at most sum_a |n_a| rho_a. With n . f >= cos(keep_deg) and Cauchy-Schwarz (|n| =
    1), the slack is at least cos(keep_deg) D / 2 - |p_i - c_i| - d / 2 and the reach at most
    |rho_i|; row j likewise with |p_j - c_j|. So neither end can bind where cos(keep_deg) D / 2 -
    d / 2 >= |p_v - c_v| + |rho_v| for v = i and j (coinciding predictions, D = 0: "may
    bind")."""
    k = pos.shape[0]
    if not len(pairs):
        return np.zeros((0, k), dtype=bool)
    i, j = pairs[:, 0], pairs[:, 1]
    p = np.ascontiguousarray(pos.transpose(1, 0, 2))  # (N, K, 3)
    off = p - centre.transpose(1, 0, 2)
    rad = radius.transpose(1, 0, 2)
    give = (np.sqrt(np.einsum("nka,nka->nk", off, off))
            + np.sqrt(np.einsum("nka,nka->nk", rad, rad)))  # (N, K)
    diff = p[j] - p[i]  # (P, K, 3)
    dist = np.sqrt(np.einsum("pka,pka->pk", diff, diff))
    lower = 0.5 * math.cos(math.radians(keep_deg)) * dist - 0.5 * separation
    return np.asarray(lower < np.maximum(give[i], give[j]) + REACH_TOL)


def pair_rows_binding(normals: np.ndarray, pos: np.ndarray, centre: np.ndarray,
                      radius: np.ndarray, pairs: np.ndarray, separation: float) -> np.ndarray:
    """(P, K, 2) bool: whether the rows of the pairs (i < j) with their normals (P, K, 3, from
    i toward j) can bind at end i (..., 0) or j (..., 1) anywhere in the reachable boxes
    (possibly_binding of the rows n . x_i <= n . m - d / 2 and -n . x_j <= -n . m - d / 2)."""
    k = pos.shape[0]
    if not len(pairs):
        return np.zeros((0, k, 2), dtype=bool)
    i, j = pairs[:, 0], pairs[:, 1]
    p_i = pos[:, i].swapaxes(0, 1)  # (P, K, 3)
    p_j = pos[:, j].swapaxes(0, 1)
    h = 0.5 * np.einsum("pka,pka->pk", normals, p_i + p_j) - 0.5 * separation
    out = np.empty((pairs.shape[0], k, 2), dtype=bool)
    # As rows a . x >= lo: -n . x_i >= -h and n . x_j >= h + d.
    out[:, :, 0] = possibly_binding(-normals, -h, centre[:, i].swapaxes(0, 1),
                                    radius[:, i].swapaxes(0, 1))
    out[:, :, 1] = possibly_binding(normals, h + separation, centre[:, j].swapaxes(0, 1),
                                    radius[:, j].swapaxes(0, 1))
    return out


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
    for s in range(s_n):
        adj = _delaunay_adjacency(pos[s])
        if adj is not None:
            out[s] = adj
    return out


def _delaunay_adjacency(p: np.ndarray) -> np.ndarray | None:
    """(N, N) bool, True where two of the points p (N, 3) are Delaunay neighbours; None for a
    degenerate set (cell_neighbours: then every row is kept)."""
    codes = _delaunay_codes(p)
    if codes is None:
        return None
    n = p.shape[0]
    adj = np.zeros(n * n, dtype=bool)
    adj[codes] = True
    return adj.reshape(n, n)


def _delaunay_codes(p: np.ndarray) -> np.ndarray | None:
    """Sorted codes i N + j of the ordered pairs (both orders) of Delaunay neighbours among the
    points p (N, 3); None for a degenerate set (see cell_neighbours)."""
    n = p.shape[0]
    if n < 5:
        return None
    try:
        flat = np.ptp(p[:, 2]) < 1e-9
        tri = Delaunay(p[:, :2] if flat else p)
    except (QhullError, ValueError):
        return None
    if len(tri.coplanar):  # a point that is no vertex (coincident): keep everything
        return None
    indptr, indices = tri.vertex_neighbor_vertices
    # Qhull lists each neighbour of i once, and j among i's exactly when i is among j's.
    codes: np.ndarray = np.repeat(np.arange(n) * n, np.diff(indptr)) + indices
    codes.sort()
    return codes


def cell_rows(positions: np.ndarray, pairs: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """(P, S) bool: for the entries ``wanted`` (P, S) of the pairs (P, 2) whether they are
    Delaunay neighbours of the points ``positions`` (S, N, 3) at step s, as cell_neighbours
    says (True wherever it keeps every row); False where not wanted.

    Triangulating only where it can matter: a step with no wanted entry is not triangulated,
    nor one whose wanted pairs are all Gabriel edges - no other point within the closed ball
    that has the pair as its diameter (with a margin of 1e-9 of its squared length). Such a
    ball is an empty sphere through both points, so the pair is a Delaunay neighbour in every
    Delaunay triangulation of the points. Once one step has needed a triangulation the later
    ones (whose reachable boxes are larger) go straight to Qhull."""
    pos = np.asarray(positions, dtype=float)
    s_n = pos.shape[0]
    out = np.zeros(wanted.shape, dtype=bool)
    qhull = False
    for s in range(s_n):
        rows = np.flatnonzero(wanted[:, s])
        if not rows.size:
            continue
        a, b = pairs[rows, 0], pairs[rows, 1]
        p = pos[s]
        if not qhull:
            # (p_k - p_a) . (p_k - p_b) <= 0: p_k in the closed ball with diameter ab.
            mid = p[a] + p[b]
            w = (np.einsum("ka,ka->k", p, p)[None, :] - mid @ p.T
                 + np.einsum("qa,qa->q", p[a], p[b])[:, None])
            w[np.arange(rows.size), a] = np.inf
            w[np.arange(rows.size), b] = np.inf
            span = np.einsum("qa,qa->q", p[b] - p[a], p[b] - p[a])
            if np.all(np.min(w, axis=1) > 1e-9 * span):
                out[rows, s] = True
                continue
            qhull = True
        codes = _delaunay_codes(p)
        if codes is None:
            out[rows, s] = True
            continue
        want = a * p.shape[0] + b
        at = np.minimum(np.searchsorted(codes, want), codes.size - 1)
        out[rows, s] = codes[at] == want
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
