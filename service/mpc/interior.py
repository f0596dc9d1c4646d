"""An interior-point solve (PIQP) of a QP in OSQP's form: the bounded-time second solver.

ADMM (OSQP), warm-started from the last plan, solves a distributed vehicle's QP in a handful of
iterations on most ticks, but not on all: over a swarm64 flight, 5 % of the vehicle solves took
more than 100 iterations and the slowest 500-2,600 (7-110 ms), and a solve whose polish is
refused is only as accurate as ADMM's stopping test (its first input off by up to 1.5 m/s^2
against an exact optimum). An interior-point method's iteration count hardly depends on the
data or on a warm start (13-30 iterations on the same QPs, 1.5-9 ms including its setup), which
is what a deadline needs: a vehicle stops ADMM after ``AGENT_ADMM_MAX_ITER`` iterations and
finishes with this (docs/distributed.md, seventh round).

    minimise  1/2 z' P z + q' z   subject to   lo <= A z <= hi

Rows ``[0, n_eq)`` are equalities (``lo == hi``, the dynamics); of the others only those with a
finite bound are passed on, a bound at or beyond ``loose`` counting as infinite (OSQP's 1e30
and the agents' never-binding -1e6). The duals come back in OSQP's convention (``y > 0`` where
an upper bound binds), so that OSQP can be warm-started at the optimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp
import scipy.sparse as sp

__all__ = ["INTERIOR_EPS_ABS", "INTERIOR_EPS_REL", "INTERIOR_MAX_ITER", "InteriorSolution",
           "csc_rows", "solve_interior"]

#: PIQP's tolerances: far tighter than ADMM's (1e-4), at a cost of a few iterations; the
#: solutions agree with an interior-point reference at 1e-9 to 1e-7 in the inputs.
INTERIOR_EPS_ABS = 1e-6
INTERIOR_EPS_REL = 1e-7
#: Three times the most a vehicle's QP took in flight (21 of 888 solves over forest, 20 of
#: 3,785 over swarm64): a solve that needs more is reported unsolved (the vehicle brakes in its
#: corridor) rather than run on past the deadline.
INTERIOR_MAX_ITER = 60


@dataclass(frozen=True, eq=False)
class InteriorSolution:
    """``x`` the primal solution, ``y`` the duals of every row of A (OSQP's sign convention,
    zero for the rows left out); ``solved`` whether PIQP reports success."""

    solved: bool
    status: str
    x: np.ndarray
    y: np.ndarray
    iterations: int


def solve_interior(p_upper: sp.csc_matrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray,
                   hi: np.ndarray, n_eq: int, *, loose: float) -> InteriorSolution:
    """Solve ``min 1/2 z' P z + q' z, lo <= A z <= hi`` with PIQP; see the module docstring.
    ``p_upper`` is P's upper triangle (OSQP's form). Raises ValueError for a malformed
    problem (shapes, equality rows whose bounds differ)."""
    m, n = a.shape
    if p_upper.shape != (n, n) or q.shape != (n,) or lo.shape != (m,) or hi.shape != (m,):
        raise ValueError(f"solve_interior: P {p_upper.shape}, q {q.shape}, A {a.shape}, "
                         f"lo {lo.shape}, hi {hi.shape} do not fit together")
    if not 0 <= n_eq <= m or not np.array_equal(lo[:n_eq], hi[:n_eq]):
        raise ValueError(f"solve_interior: rows [0, {n_eq}) must be equalities (lo == hi)")
    a = a if isinstance(a, sp.csc_matrix) else sp.csc_matrix(a)
    p_upper = p_upper if isinstance(p_upper, sp.csc_matrix) else sp.csc_matrix(p_upper)
    l_in, h_in = lo[n_eq:], hi[n_eq:]
    lower = l_in > -loose
    upper = h_in < loose
    rows = np.flatnonzero(lower | upper)
    h_l = np.where(lower[rows], l_in[rows], -np.inf)
    h_u = np.where(upper[rows], h_in[rows], np.inf)
    equalities, g = csc_rows(a, np.arange(n_eq), n_eq + rows)
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = INTERIOR_EPS_ABS
    solver.settings.eps_rel = INTERIOR_EPS_REL
    solver.settings.max_iter = INTERIOR_MAX_ITER
    solver.setup(p_upper, q, equalities, lo[:n_eq], g, h_l, h_u)
    status = solver.solve()
    res = solver.result
    y = np.zeros(m)
    y[:n_eq] = res.y
    y[n_eq + rows] = np.asarray(res.z_u) - np.asarray(res.z_l)
    x = np.array(res.x, dtype=float)
    solved = status == piqp.PIQP_SOLVED and bool(np.all(np.isfinite(x)))
    name = str(status).rsplit(".", 1)[-1].removeprefix("PIQP_").lower()
    return InteriorSolution(solved=solved, status=name, x=x, y=y, iterations=int(res.info.iter))


def csc_rows(a: sp.csc_matrix, *row_sets: np.ndarray) -> tuple[sp.csc_matrix, ...]:
    """For each of ``row_sets`` (increasing row indices of ``a``), those rows of ``a`` as a CSC
    matrix, in one pass over ``a``'s entries: scipy's CSR round trip and fancy indexing cost
    ~0.6 ms a call here, 40 % of a vehicle's interior-point solve."""
    m, n = a.shape
    which = np.full(m, -1, dtype=np.int64)       # the set each row goes to
    where = np.zeros(m, dtype=np.int64)          # ... and its index there
    for s, rows in enumerate(row_sets):
        which[rows] = s
        where[rows] = np.arange(rows.size)
    col = np.repeat(np.arange(n), np.diff(a.indptr))
    dest = which[a.indices]
    out = []
    for s, rows in enumerate(row_sets):
        keep = dest == s
        indptr = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(np.bincount(col[keep], minlength=n), out=indptr[1:])
        # The map from a row to its index in the set is increasing: each column's entries
        # stay sorted, as CSC wants.
        out.append(sp.csc_matrix((a.data[keep], where[a.indices[keep]].astype(np.int32), indptr),
                                 shape=(rows.size, n)))
    return tuple(out)
