"""The KKT test of a QP's candidate solution (service.mpc.optimality): the optimum passes it,
and a point off it, infeasible, with a multiplier of the wrong sign or on a row that does not
bind, or not finite, does not."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from service.mpc.interior import solve_interior
from service.mpc.optimality import is_optimal


def _qp(seed: int):
    """A random strictly convex QP in OSQP's form with 4 equalities and 30 two-sided rows,
    of which some bind at its optimum."""
    rng = np.random.default_rng(seed)
    n = 12
    m = rng.normal(size=(n, n))
    p = sp.csc_matrix(m @ m.T + n * np.eye(n))
    q = rng.normal(size=n) * 20
    a = sp.csc_matrix(rng.normal(size=(34, n)))
    x_eq = rng.normal(size=n) * 0.1
    lo = np.concatenate([a[:4] @ x_eq, -np.abs(rng.normal(size=30))])
    hi = np.concatenate([a[:4] @ x_eq, np.abs(rng.normal(size=30))])
    sol = solve_interior(sp.triu(p, format="csc"), q, a, lo, hi, 4, loose=1e20)
    assert sol.solved
    return p, q, a, lo, hi, sol


@pytest.mark.parametrize("seed", range(5))
def test_the_optimum_passes(seed: int) -> None:
    p, q, a, lo, hi, sol = _qp(seed)
    assert np.sum(np.abs(sol.y[4:]) > 1e-6) > 0                 # some inequality binds
    assert is_optimal(p, q, a, lo, hi, sol.x, sol.y)


@pytest.mark.parametrize("seed", range(5))
def test_what_is_not_the_optimum_fails(seed: int) -> None:
    p, q, a, lo, hi, sol = _qp(seed)
    x, y = sol.x, sol.y
    rng = np.random.default_rng(seed + 100)
    # Off the optimum: stationarity breaks.
    assert not is_optimal(p, q, a, lo, hi, x + 1e-3 * rng.normal(size=x.size), y)
    # A binding inequality's multiplier with the wrong sign.
    binding = 4 + int(np.argmax(np.abs(y[4:])))
    flipped = y.copy()
    flipped[binding] = -flipped[binding]
    assert not is_optimal(p, q, a, lo, hi, x, flipped)
    # A multiplier on a row that does not bind (complementarity).
    free = 4 + int(np.argmin(np.abs(y[4:])))
    extra = y.copy()
    extra[free] = 1.0
    assert not is_optimal(p, q, a, lo, hi, x, extra)
    # Infeasible: a bound moved past the point.
    tight = hi.copy()
    tight[free] = (a @ x)[free] - 1e-3
    assert not is_optimal(p, q, a, lo, tight, x, y)
    # Not finite.
    bad = x.copy()
    bad[0] = np.nan
    assert not is_optimal(p, q, a, lo, hi, bad, y)
