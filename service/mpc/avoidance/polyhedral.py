"""Polyhedral (convex) avoidance, Eq. 15-16, as one sparse QP solved with OSQP.

For each drone i, obstacle o in reach and step s the free space is under-approximated by the
half-space n^T p_i(s) >= g + R_drone + margin whose normal points from o's closest point (o as
predicted at s dt) to the linearisation point: the warm start's predicted position of i at step s
(the shifted previous plan, or x0 propagated with zero input). g = max_{w in W_o} n^T w (Eq. 16,
written with the outward normal): n^T c + R for a cylinder, the max over the vertices for a prism;
bounded obstacles may instead get their top / bottom plane. Drone pairs get
n_ij^T (p_j(s) - p_i(s)) >= 2 R_drone + margin with n_ij from the linearisation point.

Feasibility: every avoidance row owns a slack sigma >= 0 (an exact L1 penalty, weight
SLACK_WEIGHT, plus a tiny quadratic term for strict convexity). One slack per row rather than per
pair keeps the KKT system block-local in time; a shared slack would couple all steps of a pair and
fill the factorisation. A solution with sigma > SLACK_TOL is reported
as success=False, so conflicting hard constraints degrade into a failed-but-finite plan.

Trust region and sparsity: see selection.py (positions stay within rho_s per axis of the
linearisation point; only pairs and obstacles that can come into contact get rows).

Structure: the matrices are built once; obstacle slots (the same count per drone) and the pair set
are reserved, inactive rows get infinite bounds, and per tick only q, l, u and A's values change
(``update(q=, l=, u=, Ax=)``). ``prepare`` (FormationMPC.warm_up) reserves selection.WARM_UP_SLOTS
slots per drone and the pairs of selection.warm_up_pairs before flight, so that the structure does
not change in flight. A pair outside the reserve is kept apart by a plane through its midpoint, one
row per drone in free obstacle slots. A drone that needs more rows than reserved would mean a
rebuild (40-75 ms of OSQP set-up at N = 16, more than the budget); after ``prepare`` there is
none on the control path: the terms over the slots are kept apart by bounds on one coordinate
per step instead (axis_bounds: a valid, more conservative separation that changes only the
variable box, no row). Before ``prepare`` (a controller never warmed up) the problem is rebuilt
(counted in ``builds``). Where a KKT refactorisation is dear
(KEEP_NORMALS_MIN_REFACTOR_S and up: forest), a row keeps its previous normal while the fresh one
stays within NORMAL_KEEP_DEG (no change of A, so no refactorisation); cheaper ones are paid every
tick, since a stale linearisation costs ADMM more than the refactorisation saves (see solve).

Deadline: OSQP stops at ``time_limit``, set each tick to what is left of the tick's deadline (OSQP
counts the refactorisation of ``update(Ax=)`` in it, except in the first solve after a set-up,
which ``prepare`` therefore runs). A solve stopped by it returns its last
iterate marked ``truncated``; the controller checks that plan before using it (controller.py).
The refactorisation itself cannot be interrupted (15-45 ms of CPU at N = 16, several times that in
wall time on a loaded machine), so the budget is made binding before it starts: when what is left
is less than REFACTOR_HEADROOM times the longest recent refactorisation (its tail is what must
fit; ``prepare`` times two to start from), the rows keep last tick's
normals (a valid separation whatever the angle, see solve) and A is not touched; when they cannot
(rows never written), or when less than MIN_START_S is left at all, no QP is started and the
result is a failure that says so, for the controller's fallback plan.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Protocol

import numpy as np
import osqp
import scipy.sparse as sp

from ..layout import Layout
from ..problem import MethodOutput, Problem, Tick
from ..separation import pair_growth, pair_separation
from .base import AvoidanceMethod
from .geometry import linearised_halfspaces, pair_normals, support
from .registry import register
from .selection import (
    PAIR_HYSTERESIS,
    close_pairs,
    grow_slots,
    reserved_pairs,
    select,
    slot_assignment,
    warm_up_pairs,
)

INF = 1e30
#: Bound (m, m/s, m/s^2) standing for "none" in a large QP; never binding, but finite (see
#: solve). Used from FINITE_BOUNDS_MIN_VARS variables on, where the KKT refactorisation it saves
#: (15-45 ms at N = 16) outweighs the extra ADMM iterations it costs a small problem (measured:
#: forest median 46 -> 22 ms, case2 p99 26 -> 40 ms).
FAR_BOUND = 1e6
FINITE_BOUNDS_MIN_VARS = 2000
SLACK_WEIGHT = 1e4
SLACK_QUAD = 1.0
SLACK_TOL = 1e-2
#: OSQP's initial ADMM step size (its default), restored by forget_duals.
OSQP_RHO = 0.1
#: OSQP's tolerances; the absolute one in the problem's units (m, m/s, m/s^2 on the rows). The
#: solves are posed in a frame centred on the fleet (FormationMPC._tick); in the fleet frame,
#: the relative tolerance (eps_rel |A z|, eps_rel |q|) had made the effective one a few mm at
#: case2's 0-30 m from the origin and 4 cm at 400 m. Centred, 1e-4 / 1e-4 made case2's p99
#: 31-41 ms (quiet); 3e-3 / 1e-4 gives 22-23 ms at any distance, 3x inside SLACK_TOL. A looser
#: relative one (2e-3 / 3e-4: p99 13-18 ms) cost the PX4 stubs' cruise formation RMS 0.14 ->
#: 0.28-0.32 m (docs/benchmarks.md, "Sixth pass").
OSQP_EPS_ABS = 3e-3
OSQP_EPS_REL = 1e-4
#: Where the KKT system is cheap to factor (typical refactorisation below POLISH_MAX_REFACTOR_S:
#: case1, case2, crossing, swap; not forest), OSQP polishes: from ADMM's guess of the active set
#: it solves the reduced KKT system once, which gives the exact optimum when the guess is right
#: (85-90 % of case2's ticks). OSQP's dual tolerance is eps_rel |q|, and |q| is the avoidance
#: slacks' weight (SLACK_WEIGHT): at 1e-4 ADMM stopped 0.16 m/s^2 off the optimal first input on
#: the hard ticks after 300-700 iterations, the whole solve-time tail. With polish ADMM only has to
#: find the active set: eps_rel 3e-4 there. Case2 p99 22-23 -> 13-15 ms (polyhedral), 21-22 ->
#: 16-19 ms (penalty-linear), PX4 stubs' cruise formation RMS 0.136 -> 0.108-0.113 m
#: (docs/benchmarks.md, "Seventh pass"). A polish whose guess was wrong is discarded by OSQP (the
#: ADMM iterate stays).
OSQP_EPS_REL_POLISHED = 3e-4
POLISH_MAX_REFACTOR_S = 0.01
OSQP_SETTINGS = dict(
    rho=OSQP_RHO, verbose=False, eps_abs=OSQP_EPS_ABS, eps_rel=OSQP_EPS_REL, polishing=False,
    warm_starting=True,
    max_iter=4000, adaptive_rho=True, check_termination=10,
    # OSQP 1.x also stops on a relative duality gap by default; against this objective (a
    # constant of ~2e4 from the absolute positions) it is the last test met, and on the hard
    # ticks it kept ADMM going for hundreds of iterations after the primal and dual residuals
    # had met eps (case2: the slowest tick 680 -> 390 iterations, ticks over 300 from 8 to 3).
    check_dualgap=False,
)
#: OSQP status of a solve stopped by the time budget: its last iterate is a candidate plan (the
#: iteration cap stays a failure).
CUT_SHORT = ("run time limit reached",)
#: Seconds kept from the deadline for what follows the QP (plan checks, cost, result).
POST_SOLVE_S = 0.002
#: OSQP refuses time_limit <= 0; past the deadline it gets this and stops at once.
MIN_TIME_LIMIT_S = 1e-6
#: A half-space row keeps its previous normal while the fresh one is within this angle of it.
NORMAL_KEEP_DEG = 20.0
#: Rows keep their normals (above) only when the expected refactorisation takes at least this
#: long (s); cheaper ones are always paid (see solve).
KEEP_NORMALS_MIN_REFACTOR_S = 0.01
#: A refactorisation is started only with this many times its expected wall time left.
REFACTOR_HEADROOM = 1.2
#: The expected refactorisation time is the longest wall time of this many recent ones (the
#: refactorisation cannot be interrupted, so it is sized by its tail: forest took 38-49 ms where
#: the median said 17-29 and was started with ~29 ms left, docs/benchmarks.md fifth pass) ...
REFACTOR_WINDOW = 8
#: ... each shrunk by this factor for every tick that kept its normals for want of time, so that
#: one preempted refactorisation or a slow spell that has passed ages out (the normals then
#: refresh within a few ticks).
REFACTOR_DECAY = 0.8
#: Refactorisations timed by prepare() to seed the estimate.
PREPARE_REFACTORS = 2
#: No QP is started with less than this (s) left before the deadline (its Python assembly alone
#: takes about a millisecond).
MIN_START_S = 0.002
#: Narrowest variable box (m) an axis bound may leave (axis_bounds): OSQP turns a row with
#: l = u into an equality, a change of row type that refactors its KKT system.
MIN_BOX_WIDTH = 1e-3
_KEEP_COS = float(np.cos(np.radians(NORMAL_KEEP_DEG)))


class OSQPInfo(Protocol):
    status: str
    iter: int
    status_polish: int


class OSQPResult(Protocol):
    x: np.ndarray | None
    info: OSQPInfo


class OSQPSolver(Protocol):
    """What the core uses of ``osqp.OSQP`` (which ships no types): the typed face of the solver
    in every signature here and in distributed/agent.py."""

    def setup(self, P: object, q: np.ndarray, A: object, l: np.ndarray,  # noqa: E741
              u: np.ndarray, **settings: object) -> None: ...
    def update(self, **data: np.ndarray) -> None: ...
    def update_settings(self, **settings: float) -> None: ...
    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None: ...
    def solve(self, raise_error: bool | None = None) -> OSQPResult: ...


def new_osqp() -> OSQPSolver:
    """A fresh OSQP solver, typed."""
    solver: OSQPSolver = osqp.OSQP()
    return solver


# The helpers below are shared with the distributed agent's QP (distributed/agent.py), which has
# the same static rows, the same CSC bookkeeping and the same OSQP update / warm-start policy.
def static_entries(lay: Layout) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray],
                                         int]:
    """COO entries (row, column, value lists) of the rows every QP starts with: dynamics, jerk
    (the first block against u_prev) and the variable box, and how many rows they take."""
    rows, cols, vals = [], [], []
    r0 = 0
    for block in (lay.dynamics, lay.jerk, sp.eye(lay.nz, format="coo")):
        coo = block.tocoo()
        rows.append(coo.row + r0)
        cols.append(coo.col)
        vals.append(coo.data)
        r0 += block.shape[0]
    return rows, cols, vals, r0


def csc_order(rows: np.ndarray, cols: np.ndarray,
              shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map the entry order of (rows, cols) to CSC storage order, so that Ax updates are one
    gather: (perm, indices, indptr) with A.data = values[perm]."""
    order = sp.csc_matrix((np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=shape)
    return order.data.astype(np.int64) - 1, order.indices.copy(), order.indptr.copy()


def update_rows(solver: OSQPSolver, ax: np.ndarray, last_ax: np.ndarray | None,
                **vectors: np.ndarray) -> np.ndarray:
    """``solver.update(**vectors)``, with ``Ax=ax`` only when A's values moved since ``last_ax``
    (changing A refactors the KKT system); returns the values now in the solver."""
    if last_ax is None or not np.array_equal(ax, last_ax):
        solver.update(Ax=ax, **vectors)
        return ax
    solver.update(**vectors)
    return last_ax


def warm_start(solver: OSQPSolver, z0: np.ndarray, n_rows: int, zero_duals: bool) -> None:
    """Warm-start the primal at ``z0``; with ``zero_duals`` start as freshly set up: initial rho
    (adaptive rho may have moved it) and zero duals for the ``n_rows`` rows."""
    if zero_duals:
        solver.update_settings(rho=OSQP_RHO)
        solver.warm_start(x=z0, y=np.zeros(n_rows))
    else:
        solver.warm_start(x=z0)


@register
class PolyhedralAvoidance(AvoidanceMethod):
    name = "polyhedral"
    hard = True

    def __init__(self, problem: Problem, reserve_pairs: bool = True) -> None:
        super().__init__(problem)
        #: Reserve the warm-up pair rows (selection.warm_up_pairs) before flight. Off for a QP
        #: that never gets avoidance rows (penalty-linear's QP without rows), where they would
        #: only add inactive rows and slack variables to every ADMM iteration.
        self._reserve_pairs = reserve_pairs
        self._solver: OSQPSolver | None = None
        self._slots = 0
        self._pairs: tuple[tuple[int, int], ...] = ()
        self._pair_pos: dict[tuple[int, int], int] = {}
        self._zero_duals = False
        #: Wall times (s) of the recent KKT refactorisations (updates with new A values), and
        #: the expected one (see REFACTOR_DECAY).
        self._refactors: deque[float] = deque(maxlen=REFACTOR_WINDOW)
        #: The A values last sent (None: the set-up's; the first update sends them once more,
        #: which refactors with the solver's current step sizes).
        self._last_ax: np.ndarray | None = None
        #: Set by prepare(): from then on a tick needing more rows than reserved is not a
        #: rebuild on the control path (40-75 ms of set-up at N = 16) but axis bounds (solve).
        self._prepared = False
        #: Solves that sent new A values (each a KKT refactorisation), counted like ``builds``:
        #: a tick that kept last tick's normals for want of time leaves it unchanged.
        self.refactorisations = 0
        #: Solves whose plan is OSQP's polished solution (POLISH_MAX_REFACTOR_S), and whether
        #: the solver polishes now (a set-up does not: OSQP_SETTINGS).
        self.polished = 0
        self._polishing = False

    def reset(self) -> None:
        """Forget the solver state (duals, adapted rho): the next solve sets OSQP up afresh,
        with the reserved slot and pair counts kept (they only grow)."""
        self._solver = None

    def prepare(self, tick: Tick, obstacle_slots: int) -> float:
        t0 = time.perf_counter()
        warm = warm_up_pairs(self.problem, tick) if self._reserve_pairs else ()
        pairs = tuple(sorted(set(warm) | set(self._pairs)))
        self._build(grow_slots(self._slots, obstacle_slots), pairs)
        self._prepared = True
        # Measure the refactorisation before flight, so that the first ticks do not start one
        # on no estimate (an Ax update with the set-up's values refactors all the same).
        assert self._solver is not None
        for _ in range(PREPARE_REFACTORS):
            t_update = time.perf_counter()
            self._solver.update(Ax=self._values[self._perm])
            self._refactors.append(time.perf_counter() - t_update)
        # OSQP's time limit counts the set-up, not the updates, in the first solve after a
        # set-up: a QP prepared but first solved in flight (an NLP's fallback, penalty-linear's
        # backstop) ran its refactorisation outside the limit (forest explicit: 30.7 ms of
        # update, the tick 73 ms against its 49). One solve of the empty problem (every row
        # free, q = 0: z = 0 at once) ends that first run here.
        self._solver.solve(raise_error=False)
        return time.perf_counter() - t0

    def forget_duals(self) -> None:
        """Keep the built OSQP problem; the next solve starts from zero duals."""
        self._zero_duals = True

    # ---------------------------------------------------------------- build
    def _build(self, slots: int, pairs: tuple[tuple[int, int], ...]) -> None:
        self.builds += 1
        self._zero_duals = False
        lay = self.problem.layout
        n, k, nz = lay.n, lay.k, lay.nz
        self._slots, self._pairs = slots, pairs
        self._pair_pos = {p: m for m, p in enumerate(pairs)}
        self._pair_i = np.array([p[0] for p in pairs], dtype=np.intp)
        self._pair_j = np.array([p[1] for p in pairs], dtype=np.intp)
        #: Rows written since the build: only those are kept while close to the fresh normal
        #: (the build's +x is kept only by a tick short of time).
        self._obs_written = np.zeros((n, slots), dtype=bool)
        self._pair_written = np.zeros(len(pairs), dtype=bool)
        n_os, n_ps = n * slots * k, len(pairs) * k
        self._nvar = nz + n_os + n_ps
        nv = self._nvar
        rows, cols, vals, r0 = static_entries(lay)
        self._static_nnz = int(sum(len(v) for v in vals))
        self._row_dyn = lay.dynamics.shape[0]
        self._row_jerk = self._row_dyn
        self._row_box = self._row_dyn + lay.nu
        self._row_obs = r0
        pos = lay.pos_idx()
        # Obstacle rows (i, slot, s): n . p_i(s) + sigma_{i,slot} >= h.
        ii, _, ll = np.meshgrid(np.arange(n), np.arange(slots), np.arange(1, k + 1),
                                 indexing="ij")
        obs_rows = r0 + np.arange(n * slots * k).reshape(n, slots, k)
        sig = nz + np.arange(n_os).reshape(n, slots, k)
        if n_os:
            rr = np.repeat(obs_rows[..., None], 4, axis=-1)
            cc = np.concatenate([pos[ll, ii], sig[..., None]], axis=-1)
            rows.append(rr.ravel())
            cols.append(cc.ravel())
            # Until a row is written its normal is +x: a unit vector, so that with its support
            # offset it is a valid separation that a tick short of time may keep (see solve).
            vals.append(np.broadcast_to([1.0, 0.0, 0.0, 1.0], rr.shape).ravel())
        r0 += n * slots * k
        self._row_pair = r0
        if n_ps:
            n_pairs = len(pairs)
            pi = np.array([p[0] for p in pairs])
            pj = np.array([p[1] for p in pairs])
            steps = np.arange(1, k + 1)
            pr = r0 + np.arange(n_ps).reshape(n_pairs, k)
            ci = pos[steps[None, :], pi[:, None]]  # (P, K, 3)
            cj = pos[steps[None, :], pj[:, None]]
            cs = (nz + n_os + np.arange(n_ps)).reshape(n_pairs, k, 1)
            cc = np.concatenate([ci, cj, cs], axis=-1)
            rows.append(np.repeat(pr[..., None], 7, axis=-1).ravel())
            cols.append(cc.ravel())
            vals.append(np.broadcast_to([-1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0], cc.shape).ravel())
        r0 += n_ps
        self._row_slack = r0
        if n_os + n_ps:
            rows.append(r0 + np.arange(n_os + n_ps))
            cols.append(nz + np.arange(n_os + n_ps))
            vals.append(np.ones(n_os + n_ps))
        r0 += n_os + n_ps
        self._m = r0
        rows_a = np.concatenate(rows)
        cols_a = np.concatenate(cols)
        self._values = np.concatenate(vals).astype(float)
        self._a_shape = (r0, nv)
        self._perm, self._a_indices, self._a_indptr = csc_order(rows_a, cols_a, self._a_shape)
        hess = sp.block_diag(
            [self.problem.cost.hessian, SLACK_QUAD * sp.eye(n_os + n_ps)], format="csc"
        ) if n_os + n_ps else self.problem.cost.hessian
        self._p = sp.triu(hess, format="csc")
        a = sp.csc_matrix((self._values[self._perm], self._a_indices, self._a_indptr),
                          shape=self._a_shape)
        self._q_slack = np.full(n_os + n_ps, SLACK_WEIGHT)
        solver = new_osqp()
        solver.setup(P=self._p, q=np.zeros(nv), A=a, l=np.full(r0, -INF), u=np.full(r0, INF),
                     **OSQP_SETTINGS)
        self._solver = solver
        self._polishing = False
        self._last_ax = None

    # ---------------------------------------------------------------- solve
    def refactor_s(self) -> float:
        """Expected wall time (s) of a KKT refactorisation: the longest of the recent ones (0
        before the first), each shrunk while the normals are kept for want of time."""
        return max(self._refactors, default=0.0)

    def typical_refactor_s(self) -> float:
        """Median of the recent refactorisation times (0 before the first): whether keeping
        normals is worth it at all depends on the typical cost, not on one preempted one."""
        return float(np.median(self._refactors)) if self._refactors else 0.0

    def _age_refactors(self) -> None:
        """A tick kept its normals for want of time: shrink the recent refactorisation times
        (REFACTOR_DECAY) so that an outlier does not keep the normals for ever."""
        self._refactors = deque((REFACTOR_DECAY * v for v in self._refactors),
                                maxlen=REFACTOR_WINDOW)

    def _not_started(self, tick: Tick, why: str, build: float = 0.0,
                     reason: str = "no time") -> MethodOutput:
        """No QP this tick (no time for OSQP, or no consistent bounds): its iterate would be the
        warm start, so that is the (truncated) answer, for the controller to check like any
        cut-short plan."""
        return MethodOutput(u_blocks=np.array(tick.guess_u, dtype=float), ok=True,
                            status=f"osqp: not started, {reason} ({why}); the warm start is "
                                   "its iterate", iterations=0, build_time_s=build,
                            truncated=True)

    def solve(self, tick: Tick) -> MethodOutput:
        prob = self.problem
        lay = prob.layout
        cfg = prob.config
        ap = cfg.avoidance_params
        n, k, nz = lay.n, lay.k, lay.nz
        left = tick.deadline - time.perf_counter()
        if self._solver is not None and left < MIN_START_S:
            return self._not_started(tick, f"{1e3 * max(left, 0.0):.1f} ms left of the budget")
        rho, combos, pairs_now, vlo, vhi = select(prob, tick)
        guess = tick.guess_x
        extra = [p for p in pairs_now if p not in self._pair_pos]
        counts = np.bincount([i for i, _ in combos] + [d for p in extra for d in p],
                             minlength=n)
        need = int(counts.max()) if len(counts) else 0
        build = 0.0
        boxed = ""
        if self._solver is not None and need > self._slots and self._prepared:
            # Sized at warm-up and still too small: no rebuild on the control path. The terms
            # that fit no row are held by bounds on single coordinates (axis_bounds).
            combos, extra, over_obs, over_pairs = fit_slots(combos, extra, self._slots, n)
            vlo, vhi = axis_bounds(prob, tick, over_obs, over_pairs, vlo, vhi)
            if np.any(vhi - vlo < MIN_BOX_WIDTH):
                return self._not_started(
                    tick, f"{len(over_obs)} obstacle and {len(over_pairs)} pair terms over the "
                    f"{self._slots} reserved slots, their axis bounds conflict with the box",
                    reason="no consistent bounds")
            boxed = (f"; {len(over_obs)} obstacle and {len(over_pairs)} pair terms over the "
                     f"{self._slots} reserved slots held by axis bounds")
            need = self._slots
        if self._solver is None or need > self._slots:
            t0 = time.perf_counter()
            reserve = close_pairs(prob, tick, rho, PAIR_HYSTERESIS)
            # The pair set only grows and one obstacle slot is reserved once anything is
            # in reach, so that rebuilds stay rare (inactive rows have l = -inf: no effect).
            c_need = np.bincount([i for i, _ in combos], minlength=n)
            self._build(grow_slots(self._slots, max(int(c_need.max()) if combos else 0,
                                                    int(bool(tick.obstacle_pairs)))),
                        reserved_pairs(tick, reserve, pairs_now, self._pairs))
            build = time.perf_counter() - t0
            extra = []
        # The budget is for solving: a construction (none in flight after warm_up) extends it.
        deadline = tick.deadline + build
        assert self._solver is not None
        slots = self._slots
        lo = np.full(self._m, -INF)
        hi = np.full(self._m, INF)
        rhs = lay.dynamics_rhs(tick.x0)
        lo[: self._row_dyn] = rhs
        hi[: self._row_dyn] = rhs
        jl, jh = lay.jerk_bounds(tick.u_prev, cfg.limits)
        lo[self._row_jerk: self._row_box] = jl
        hi[self._row_jerk: self._row_box] = jh
        lo[self._row_box: self._row_obs] = np.maximum(vlo, -INF)
        hi[self._row_box: self._row_obs] = np.minimum(vhi, INF)
        values = self._values
        # Obstacle half-spaces. Only the rows of active slots are written: an inactive row has
        # l = -inf (never binding), so its coefficients are left as they were, and a tick whose
        # active rows did not move leaves A unchanged (no KKT refactorisation, see below).
        # A half-space with ANY unit normal n, offset by the obstacle's support in direction n
        # (or 2 R_drone + margin for a pair), is a valid separation: the freshly linearised
        # normal is the least conservative one, not the only safe one. Writing new normals
        # changes A, and OSQP then refactors its KKT system (the largest cost per tick, 15-30 ms
        # at N = 16). So a row keeps last tick's horizontal normal while the fresh one is within
        # NORMAL_KEEP_DEG of it (its offset recomputed for the kept normal); once any active row
        # has turned further, all rows take their fresh normals and A is refactored.
        keep = usable = pairs_valid = True
        obstacle_rows = []
        if slots:
            times = cfg.dt * np.arange(1, k + 1)
            start = self._static_nnz
            oblock = values[start: start + n * slots * k * 4].reshape(n, slots, k, 4)
            for o, members in slot_assignment(combos, n).items():
                di = np.array([m[0] for m in members])
                sl = np.array([m[1] for m in members])
                pts = guess[1:, di, :3].transpose(1, 0, 2).reshape(-1, 3)
                tt = np.tile(times, len(di))
                ob = tick.obstacles[o]
                # Linearisation points inside the inflated obstacle: pass on the near side.
                nrm, off = linearised_halfspaces(ob, pts, tt, tick.x0[di], ap.r_drone + ap.margin)
                old = oblock[di, sl, :, :3].reshape(-1, 3)
                valid, close = _kept_normals(old, nrm, horizontal=True)
                close = close and bool(np.all(self._obs_written[di, sl]))
                usable, keep = usable and valid, keep and close
                obstacle_rows.append((di, sl, ob, tt, nrm, off, old, valid, o))
        # A pair outside the reserved rows (the fleet spread out since warm-up) is kept apart
        # by a plane through the midpoint of its linearisation points, one row per drone in a
        # free obstacle slot (R_drone + margin / 2 each side): more conservative than a pair
        # row, but no rebuild on the control path.
        split_rows = []
        if extra:
            slot_of = np.bincount([i for i, _ in combos], minlength=n)
            for i, j in extra:
                gi, gj = guess[1:, i, :3], guess[1:, j, :3]
                nij = pair_normals(gi, gj, np.tile(tick.x0[j, :3] - tick.x0[i, :3], (k, 1)))
                mid = 0.5 * (gi + gj)
                olds = [oblock[d, slot_of[d], :, :3].copy() for d in (i, j)]
                valid, close = _kept_normals(olds[1], nij, horizontal=False)
                close = close and bool(self._obs_written[i, slot_of[i]]
                                       and self._obs_written[j, slot_of[j]])
                valid = valid and np.allclose(olds[0], -olds[1])
                usable, keep = usable and valid, keep and valid and close
                half = 0.5 * float(pair_growth(tick.pair_grow, np.array([i]), np.array([j]))[0])
                for d, sign, old in ((i, -1.0, olds[0]), (j, 1.0, olds[1])):
                    split_rows.append((d, int(slot_of[d]), sign * nij, mid, old, half, valid,
                                       (i, j)))
                    slot_of[d] += 1
        pairs_now = tuple(p for p in pairs_now if p in self._pair_pos)
        n_ps = len(self._pairs)
        if n_ps and pairs_now:
            act = np.array([self._pair_pos[p] for p in pairs_now], dtype=np.intp)
            pi = self._pair_i[act]
            pj = self._pair_j[act]
            n_act = len(act)
            gi = guess[1:, pi, :3].transpose(1, 0, 2).reshape(-1, 3)
            gj = guess[1:, pj, :3].transpose(1, 0, 2).reshape(-1, 3)
            fb = np.repeat(tick.x0[pj, :3] - tick.x0[pi, :3], k, axis=0)
            pnrm = pair_normals(gi, gj, fb).reshape(n_act, k, 3)
            start = self._static_nnz + n * slots * k * 4
            pblock = values[start: start + n_ps * k * 7].reshape(n_ps, k, 7)
            valid, close = _kept_normals(pblock[act, :, 3:6].reshape(-1, 3),
                                         pnrm.reshape(-1, 3), horizontal=False)
            close = close and bool(np.all(self._pair_written[act]))
            usable, keep = usable and valid, keep and close
            pairs_valid = valid
        # Kept normals are a linearisation about an older point: valid, but the longer they are
        # kept the further the QP's optimum moves from the warm start (and the nearer the rows
        # come to conflicting with the trust box and the dynamics), which costs ADMM hundreds
        # of iterations when the normals finally refresh (case2: ticks of 500-4000 iterations,
        # the whole solve-time tail). Worth it only where a refactorisation is dear (forest
        # N = 16: 15-45 ms); below KEEP_NORMALS_MIN_REFACTOR_S the rows always take fresh ones.
        if keep and self.typical_refactor_s() < KEEP_NORMALS_MIN_REFACTOR_S:
            keep = False
        # New normals mean a refactorisation, which runs to its end whatever the time limit:
        # without the time for it, keep last tick's normals (valid, only more conservative) or,
        # where there are none yet, start nothing.
        forced = ""
        left = deadline - time.perf_counter() - POST_SOLVE_S
        refactor_s = self.refactor_s()
        if not keep and np.isfinite(deadline) and left < REFACTOR_HEADROOM * refactor_s:
            why = (f"{1e3 * max(left, 0.0):.1f} ms left, a refactorisation takes "
                   f"{1e3 * refactor_s:.1f} ms")
            self._age_refactors()
            keep = True
            forced = f"; last tick's normals kept ({why})"
            if not usable:
                # Rows whose normals cannot be kept (a split pair's rows that held another
                # term): their terms are held by axis bounds this tick, no A change either.
                bad_obs = [(int(i), o) for di, *_, valid, o in obstacle_rows if not valid
                           for i in di]
                bad_pairs = sorted({r[7] for r in split_rows if not r[6]})
                if n_ps and pairs_now and not pairs_valid:
                    bad_pairs += list(pairs_now)
                box = slice(self._row_box, self._row_obs)
                lo[box], hi[box] = axis_bounds(prob, tick, bad_obs, bad_pairs, lo[box], hi[box])
                if np.any(hi[box] - lo[box] < MIN_BOX_WIDTH):
                    return self._not_started(tick, f"{why}, no normals to keep", build)
                obstacle_rows = [r for r in obstacle_rows if r[7]]
                split_rows = [r for r in split_rows if r[6]]
                if not pairs_valid:
                    pairs_now = ()
                forced += (f"; {len(bad_obs)} obstacle and {len(bad_pairs)} pair terms without "
                           "normals to keep held by axis bounds")
        if slots:
            bounds = np.full((n, slots, k), -INF)
            for di, sl, ob, tt, nrm, off, old, _, _ in obstacle_rows:
                if keep:
                    off = support(ob, old, tt)
                else:
                    oblock[di, sl, :, :3] = nrm.reshape(len(di), k, 3)
                    self._obs_written[di, sl] = True
                bounds[di, sl] = off.reshape(len(di), k) + ap.r_drone + ap.margin
            for drone, drone_slot, nrm, mid, old, half, _, _ in split_rows:
                use = old if keep else nrm
                if not keep:
                    oblock[drone, drone_slot, :, :3] = nrm
                    self._obs_written[drone, drone_slot] = True
                bounds[drone, drone_slot] = (np.einsum("sa,sa->s", use, mid) + ap.r_drone
                                             + 0.5 * ap.margin + half)
            lo[self._row_obs: self._row_pair] = bounds.ravel()
        if n_ps and pairs_now:
            if not keep:
                pblock[act, :, :3] = -pnrm
                self._pair_written[act] = True
                pblock[act, :, 3:6] = pnrm
            pb = np.full((n_ps, k), -INF)
            pb[act] = pair_separation(ap, tick.pair_grow, pi, pj)[:, None]
            lo[self._row_pair: self._row_slack] = pb.ravel()
        lo[self._row_slack:] = 0.0
        # OSQP gives each row a step size by type (equality, inequality, or free: both bounds
        # infinite) and refactors when a bound update changes a type. Switching rows on and off
        # (avoidance rows, the trust box) would do that every tick: far finite bounds instead.
        if self._nvar >= FINITE_BOUNDS_MIN_VARS:
            np.clip(lo, -FAR_BOUND, FAR_BOUND, out=lo)
            np.clip(hi, -FAR_BOUND, FAR_BOUND, out=hi)
        q = np.concatenate([tick.q, self._q_slack])
        solver = self._solver
        # The polish runs after ADMM, outside OSQP's time limit: its factorisation (about a
        # refactorisation's time) is kept from the limit.
        after_admm = POST_SOLVE_S + (self.refactor_s() if self._polishing else 0.0)
        # Set before update(): OSQP counts the refactorisation an Ax update triggers in its limit.
        solver.update_settings(
            time_limit=max(deadline - time.perf_counter() - after_admm, MIN_TIME_LIMIT_S)
            if np.isfinite(deadline) else 1e10)
        if forced and self._last_ax is None:
            self._last_ax = values[self._perm]  # the set-up's values: nothing to send
        t_update = time.perf_counter()
        before = self._last_ax
        self._last_ax = update_rows(solver, values[self._perm], self._last_ax, q=q, l=lo, u=hi)
        if self._last_ax is not before:
            self.refactorisations += 1
            self._refactors.append(time.perf_counter() - t_update)
        # Decided on a measured refactorisation (this tick's at the latest, the first update
        # sends A): a QP method built in flight (an NLP's fallback) must not start with a
        # polish of forest's size.
        polish = bool(self._refactors) and self.typical_refactor_s() < POLISH_MAX_REFACTOR_S
        if polish != self._polishing:
            solver.update_settings(polishing=polish,
                                   eps_rel=OSQP_EPS_REL_POLISHED if polish else OSQP_EPS_REL)
            self._polishing = polish
        z0 = np.concatenate([lay.pack(tick.guess_u, tick.guess_x),
                             np.zeros(self._nvar - nz)])
        warm_start(solver, z0, self._m, self._zero_duals)
        self._zero_duals = False
        res = solver.solve(raise_error=False)
        iterations = int(res.info.iter)
        status = str(res.info.status)
        if polish and res.info.status_polish == 1:
            self.polished += 1
        truncated = status in CUT_SHORT
        ok = status in ("solved", "solved inaccurate") or truncated
        z = np.asarray(res.x, dtype=float) if res.x is not None else np.full(self._nvar, np.nan)
        if not ok or not np.all(np.isfinite(z)):
            z = np.full(self._nvar, np.nan)
            ok = truncated = False
        slack = float(np.max(z[nz:], initial=0.0)) if ok else 0.0
        if truncated:
            # The slacks of an unconverged iterate say little; the controller checks the plan's
            # clearances themselves instead.
            status = f"{status}, cut short after {iterations} iterations"
        elif ok and slack > SLACK_TOL:
            ok = False
            status = f"{status}, avoidance constraints relaxed (max slack {slack:.3g} m)"
        u_blocks = z[: lay.nu].reshape(lay.c, n, 3)
        return MethodOutput(
            u_blocks=u_blocks, ok=ok, status=f"osqp: {status}{forced}{boxed}",
            iterations=iterations,
            build_time_s=build, n_obstacle_terms=len(combos),
            n_pair_terms=len(pairs_now), slack=slack, truncated=truncated,
        )


def fit_slots(combos: list[tuple[int, int]], extra: list[tuple[int, int]], slots: int,
              n: int) -> tuple[list[tuple[int, int]], list[tuple[int, int]],
                               list[tuple[int, int]], list[tuple[int, int]]]:
    """Split a tick's obstacle combinations and unreserved pairs into those that fit ``slots``
    rows per drone (obstacles first, in order; a pair needs a free slot in both drones) and
    those over: (combos, extra pairs, combos over, pairs over)."""
    used = np.zeros(n, dtype=int)
    fit, over = [], []
    for i, o in combos:
        if used[i] < slots:
            fit.append((i, o))
            used[i] += 1
        else:
            over.append((i, o))
    fit_pairs, over_pairs = [], []
    for i, j in extra:
        if used[i] < slots and used[j] < slots:
            fit_pairs.append((i, j))
            used[i] += 1
            used[j] += 1
        else:
            over_pairs.append((i, j))
    return fit, fit_pairs, over, over_pairs


def axis_bounds(problem: Problem, tick: Tick, combos: list[tuple[int, int]],
                pairs: list[tuple[int, int]], lbx: np.ndarray,
                ubx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Variable bounds (copies of lbx / ubx) that keep the drones of ``combos`` and ``pairs``
    apart with a plane normal to one coordinate axis per step: a row-free separation (the
    variable box rows exist in every QP, and changing their bounds refactors nothing) for the
    terms that fit no reserved row.

    Obstacle (i, o) at step s: the axis closest to the linearised normal (toward the drone's
    side; vertical only for an obstacle bounded in z), p_i,a >= the obstacle's support along it
    + R_drone + margin (<= for the negative axis). Pair (i, j): the axis along which the
    linearisation points are furthest apart, each drone on its side of their midpoint by half
    the pair's separation. Each is a
    valid separation whatever the axis; it is only more conservative than the fresh normal (by
    up to sqrt(2) for obstacles, sqrt(3) for pairs)."""
    cfg = problem.config
    ap = cfg.avoidance_params
    k = problem.layout.k
    lo, hi = lbx.copy(), ubx.copy()
    pos = problem.layout.pos_idx()[1:]  # (K, N, 3)
    steps = np.arange(k)
    times = cfg.dt * np.arange(1, k + 1)
    inflated = ap.r_drone + ap.margin
    guess = tick.guess_x[1:, :, :3]

    def bound(idx: np.ndarray, value: np.ndarray, above: np.ndarray) -> None:
        # p[idx] >= value where above, p[idx] <= value elsewhere.
        lo[idx[above]] = np.maximum(lo[idx[above]], value[above])
        hi[idx[~above]] = np.minimum(hi[idx[~above]], value[~above])

    for i, o in combos:
        ob = tick.obstacles[o]
        nrm, _ = linearised_halfspaces(ob, guess[:, i], times, tick.x0[i:i + 1], inflated)
        weight = np.abs(nrm)
        if not (math.isfinite(ob.z_min) and math.isfinite(ob.z_max)):
            weight[:, 2] = -1.0  # no vertical extent to pass over or under
        axis = np.argmax(weight, axis=1)
        sign = np.where(nrm[steps, axis] < 0.0, -1.0, 1.0)
        flat = axis < 2
        e = np.zeros((k, 3))
        e[steps, axis] = sign
        reach = np.empty(k)  # sign * p_a >= reach
        reach[flat] = support(ob, e[flat], times[flat]) + inflated
        reach[~flat] = np.where(sign[~flat] > 0, ob.z_max, -ob.z_min) + inflated
        bound(pos[steps, i, axis], sign * reach, sign > 0)
    for i, j in pairs:
        d = pair_normals(guess[:, i], guess[:, j], np.tile(tick.x0[j, :3] - tick.x0[i, :3],
                                                            (k, 1)))
        axis = np.argmax(np.abs(d), axis=1)
        sign = np.where(d[steps, axis] < 0.0, -1.0, 1.0)
        mid = 0.5 * (guess[steps, i, axis] + guess[steps, j, axis])
        half = 0.5 * float(pair_separation(ap, tick.pair_grow, np.array([i]),
                                           np.array([j]))[0])
        bound(pos[steps, j, axis], mid + sign * half, sign > 0)
        bound(pos[steps, i, axis], mid - sign * half, sign < 0)
    return lo, hi


def _kept_normals(old: np.ndarray, new: np.ndarray, *, horizontal: bool) -> tuple[bool, bool]:
    """(valid, close) of the previous normals (P, 3) against the fresh ones: valid when each is a
    unit vector (horizontal when ``horizontal``: the support offset of a kept obstacle normal is
    horizontal), so that it still separates with its offset recomputed; close when also each is
    within NORMAL_KEEP_DEG of the fresh one (and the fresh ones are horizontal too). Rows never
    written hold the build's +x (obstacle and pair rows), also valid; a split pair is valid only
    with opposite normals in its two rows, which the build's are not."""
    if old.size == 0:
        return True, True
    if not np.allclose(np.einsum("pa,pa->p", old, old), 1.0, atol=1e-9):
        return False, False
    if horizontal and np.any(old[:, 2] != 0.0):
        return False, False
    if horizontal and np.any(new[:, 2] != 0.0):
        return True, False
    return True, bool(np.all(np.einsum("pa,pa->p", old, new) >= _KEEP_COS))
