"""The interior-point solve of an OSQP-form QP (service.mpc.interior): the same optimum as
OSQP solved to the end, duals in OSQP's convention, rows that cannot bind left out."""

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from service.mpc.avoidance.polyhedral import FAR_BOUND, INF
from service.mpc.interior import csc_rows, solve_interior

N_EQ = 4


def _qp(seed: int):
    """A strictly convex QP in OSQP's form with ``N_EQ`` equality rows first, then two-sided,
    one-sided, never-binding (-FAR_BOUND) and loose (both infinite) rows."""
    rng = np.random.default_rng(seed)
    n = 12
    m_half = rng.normal(size=(n, n))
    p = sp.csc_matrix(m_half @ m_half.T + 0.5 * np.eye(n))
    q = rng.normal(size=n) * 5.0
    a = sp.random(N_EQ + 16, n, density=0.4, random_state=seed, format="csc") \
        + sp.eye(N_EQ + 16, n, format="csc")
    # Feasible by construction (a random point satisfies every row); the gradient pulls the optimum
    # onto some of the bounds.
    az = a @ rng.normal(size=n)
    lo = az - np.concatenate([np.zeros(N_EQ), rng.uniform(0.1, 0.5, 16)])
    hi = az + np.concatenate([np.zeros(N_EQ), rng.uniform(0.1, 0.5, 16)])
    hi[N_EQ + 4: N_EQ + 8] = INF           # one-sided
    lo[N_EQ + 8: N_EQ + 10] = -FAR_BOUND    # never binds
    hi[N_EQ + 8: N_EQ + 10] = INF
    lo[N_EQ + 10: N_EQ + 12] = -INF         # loose
    hi[N_EQ + 10: N_EQ + 12] = INF
    return sp.triu(p, format="csc"), q, sp.csc_matrix(a), lo, hi


def _osqp(p, q, a, lo, hi, **settings):
    solver = osqp.OSQP()
    solver.setup(P=p, q=q, A=a.copy(), l=lo, u=hi, verbose=False, **settings)
    return solver


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_it_finds_the_optimum_osqp_finds_when_solved_to_the_end(seed: int) -> None:
    p, q, a, lo, hi = _qp(seed)
    sol = solve_interior(p, q, a, lo, hi, N_EQ, loose=FAR_BOUND)
    ref = _osqp(p, q, a, lo, hi, eps_abs=1e-10, eps_rel=1e-10, polishing=True,
                max_iter=100_000).solve(raise_error=False)
    assert sol.solved, sol.status
    assert ref.info.status == "solved"
    assert np.abs(sol.x - ref.x).max() < 1e-5
    assert np.abs(sol.y - ref.y).max() < 1e-4
    # Rows left out get no dual; the equalities hold.
    assert np.all(sol.y[N_EQ + 8: N_EQ + 12] == 0.0)
    assert np.abs((a @ sol.x)[:N_EQ] - lo[:N_EQ]).max() < 1e-6


@pytest.mark.parametrize("seed", [0, 1])
def test_osqp_warm_started_at_its_solution_stops_at_once(seed: int) -> None:
    """The duals are in OSQP's sign convention: OSQP started from them and the primal stops
    at its first convergence check (a sign flipped costs it tens of iterations)."""
    p, q, a, lo, hi = _qp(seed)
    sol = solve_interior(p, q, a, lo, hi, N_EQ, loose=FAR_BOUND)
    cold = _osqp(p, q, a, lo, hi, eps_abs=1e-6, eps_rel=1e-6, check_termination=1)
    cold_iters = cold.solve(raise_error=False).info.iter
    warm = _osqp(p, q, a, lo, hi, eps_abs=1e-6, eps_rel=1e-6, check_termination=1)
    warm.warm_start(x=sol.x, y=sol.y)
    warm_iters = warm.solve(raise_error=False).info.iter
    flipped = _osqp(p, q, a, lo, hi, eps_abs=1e-6, eps_rel=1e-6, check_termination=1)
    flipped.warm_start(x=sol.x, y=-sol.y)
    assert warm_iters <= 2 < cold_iters
    assert flipped.solve(raise_error=False).info.iter > warm_iters


def test_a_malformed_problem_is_refused_naming_what_is_wrong() -> None:
    p, q, a, lo, hi = _qp(0)
    with pytest.raises(ValueError, match="do not fit"):
        solve_interior(p, q[:-1], a, lo, hi, N_EQ, loose=FAR_BOUND)
    with pytest.raises(ValueError, match="equalities"):
        solve_interior(p, q, a, lo, hi, N_EQ + 1, loose=FAR_BOUND)


def test_a_solve_that_needs_more_iterations_than_allowed_is_reported_unsolved(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import service.mpc.interior as interior

    monkeypatch.setattr(interior, "INTERIOR_MAX_ITER", 2)
    sol = solve_interior(*_qp(0), N_EQ, loose=FAR_BOUND)
    assert not sol.solved and sol.iterations <= 2
    assert "iter" in sol.status


@pytest.mark.parametrize("seed", range(4))
def test_csc_rows_are_scipys_row_selection(seed: int) -> None:
    rng = np.random.default_rng(seed)
    dense = sp.random(40, 25, density=0.2, random_state=seed).toarray()
    dense[rng.integers(0, 40)] = 0.0          # a row with no entries
    a = sp.csc_matrix(dense)
    first = np.sort(rng.choice(40, 10, replace=False))
    rest = np.setdiff1d(np.arange(40), first)[::2]
    got = csc_rows(a, first, rest)
    for rows, g in zip((first, rest), got, strict=True):
        want = a.tocsr()[rows].tocsc()
        assert g.shape == want.shape and g.has_sorted_indices
        assert np.array_equal(g.toarray(), want.toarray())
    empty = csc_rows(a, np.zeros(0, dtype=np.int64))[0]
    assert empty.shape == (0, 25) and empty.nnz == 0
