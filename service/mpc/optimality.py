"""Whether a candidate solution of a QP in OSQP's form is its optimum (the KKT conditions).

    minimise  1/2 z' P z + q' z   subject to   lo <= A z <= hi

A point z with multipliers y (OSQP's sign convention: y > 0 where an upper bound binds, y < 0
where a lower one does) is the optimum of this convex QP when it is feasible, the multipliers
have the right sign and only on rows that bind, and P z + q + A' y = 0. OSQP's polish returns
such a pair from an active set guessed off an ADMM iterate, but it accepts its result on the
residuals improving on ADMM's, which a wrong guess from a poor iterate can pass: over a forest
flight, 130 of the 629 polishes OSQP accepted from iterates ADMM had not finished were not the
optimum, their inputs up to 0.27 m/s^2 off PIQP's (docs/distributed.md, ninth round). This
check is what lets such a polish be flown: a pair that passes it is the optimum, whatever
produced it.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["KKT_TOL", "is_optimal"]

#: Tolerance of every test, relative to max(1, |value|): PIQP's own (interior.py) is 1e-6.
KKT_TOL = 1e-6


def is_optimal(p: sp.spmatrix, q: np.ndarray, a: sp.csc_matrix, lo: np.ndarray, hi: np.ndarray,
               z: np.ndarray, y: np.ndarray, *, tol: float = KKT_TOL) -> bool:
    """Whether (z, y) meets the KKT conditions of ``min 1/2 z' P z + q' z, lo <= A z <= hi``
    to ``tol`` (relative to max(1, |A z|) on the rows, to max(1, max |q|) in the multipliers'
    signs and the stationarity). ``p`` is the whole symmetric P (not OSQP's upper triangle),
    ``a`` in CSC form. Non-finite input is never optimal."""
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
        return False
    m, n = a.shape
    # A z and A' y from the CSC arrays: scipy's transpose and matrix products cost several
    # times these two bincounts on a vehicle's QP (~1,300 entries).
    cols = np.repeat(np.arange(n), np.diff(a.indptr))
    az = np.bincount(a.indices, weights=a.data * z[cols], minlength=m)
    slack = tol * np.maximum(1.0, np.abs(az))
    if np.any(az < lo - slack) or np.any(az > hi + slack):
        return False
    # Multipliers within the stationarity tolerance count as zero: an interior point leaves
    # ~1e-13 on every row, and one that small moves the gradient by less than is tolerated.
    dual_tol = tol * max(1.0, float(np.max(np.abs(q), initial=0.0)))
    upper, lower = y > dual_tol, y < -dual_tol
    if np.any(hi[upper] - az[upper] > slack[upper]) or np.any(az[lower] - lo[lower] > slack[lower]):
        return False
    residual = p @ z + q + np.bincount(cols, weights=a.data * y[a.indices], minlength=n)
    return bool(np.max(np.abs(residual), initial=0.0) <= dual_tol)
