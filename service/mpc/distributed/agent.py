"""One vehicle's problem in the distributed MPC: a small QP built once and updated in place.

The vehicle's own Eq. 1 model (any per-vehicle (A, B)), the Eq. 5 input / speed / position box,
the jerk limit (the first block against u_prev) and the control horizon C come from the shared
:class:`~service.mpc.layout.Layout` (with N = 1); the tracking cost is the Eq. 6 cost of
:class:`~service.mpc.cost.TrackingCost` toward the targets the coordinator hands in (the
vehicle's own slot of the formation, or for consensus the targets its graph neighbours' plans
imply, see controller.py).

Avoidance rows are linear half-spaces a . p(s) + sigma >= lo on the position at step s = 1..K:

* obstacles: the polyhedral method's half-space (Eq. 15-16), linearised at the vehicle's own
  shared prediction, from :mod:`service.mpc.avoidance.geometry` exactly as the centralized QP
  builds it (including its "pass on the side you are on" rule for a prediction inside the
  inflated obstacle);
* neighbours: the buffered-Voronoi half of :func:`.corridor.pair_halfspaces`.

Rows that no plan of the tick can violate are left out (:func:`solve_batch`): every plan lies
in the vehicle's reachable box (:func:`.corridor.reach_box`), which at the early steps is small.

An engine solves its vehicles as one batch (:func:`solve_batch`): everything but the OSQP
calls and the slot bookkeeping - the rows, leaving rows out, the gradients, projecting the
inputs, propagating and scoring the plans - runs for all of them at once in numpy, so that the
Python cost of a tick no longer grows by a fixed ~0.5 ms per vehicle.

Both kinds share one pool of row slots (one slot = K rows), reserved by doubling and inactive with
lo = -inf, so that per tick only q, l, u and the slot coefficients change (OSQP ``update``); a
tick whose coefficients did not move skips the KKT refactorisation. To make that the common
case, a row keeps its slot from tick to tick (by obstacle id / neighbour index), a pair keeps
its separating normals while they turn less than KEEP_PAIR_DEG (the coordinator's choice, so
that both ends agree, controller.py) and the obstacle rows theirs while all turn less than
KEEP_OBSTACLE_DEG. Each slot owns one slack (shared by its K steps: the L-infinity violation of
the row) with the centralized method's exact L1 weight; a solution leaning on more than
SLACK_TOL of it is a failure (the last resort is reported, never hidden).

OSQP (ADMM) solves the QP warm from the last plan and its duals, polished; where it has not
converged after AGENT_ADMM_MAX_ITER iterations, stops "solved inaccurate", fails, or stops
unpolished with a speed past v_max, OSQP first polishes the iterate it stopped at (the active
set read off it), which is flown only where it passes the KKT test of
:mod:`service.mpc.optimality`; otherwise the interior-point method (PIQP,
:mod:`service.mpc.interior`) solves the same QP in a time that hardly depends on it, and OSQP
takes the next tick up from that optimum's duals.

The Eq. 5 limits may differ per tick (``AgentTick.limits``: a phase's speed limit): they enter
only the bounds, so one built problem serves every phase of a mission.

A failed solve brakes *inside the corridor*: the same QP (same rows) re-solved toward the
braking plan's states, so that the vehicle slows down without leaving its own half-spaces - which
is what its neighbours rely on. Only if that fails too does it fly the plain braking plan.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Sequence
from concurrent.futures import Executor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from ..avoidance.geometry import obstacle_halfspaces, predicted_clearance, side_normal, support
from ..avoidance.polyhedral import (
    FAR_BOUND,
    INF,
    OSQP_EPS_REL_POLISHED,
    OSQP_SETTINGS,
    SLACK_QUAD,
    SLACK_TOL,
    SLACK_WEIGHT,
    csc_order,
    static_entries,
    warm_start,
)
from ..avoidance.selection import grow_slots
from ..config import Limits, MPCConfig
from ..controller import project_inputs
from ..cost import TrackingCost
from ..fallback import braking_plan
from ..interior import InteriorSolution, solve_interior
from ..layout import Layout
from ..model import translation_invariant
from ..obstacles import Cylinder, Obstacle, unbounded_cylinder
from ..optimality import is_optimal
from ..terminal import stage_weights, terminal_weight
from .corridor import pair_halfspaces, possibly_binding, reach_box

__all__ = ["Agent", "AgentPlan", "AgentTick", "obstacle_rows", "solve_batch", "tick_rows"]

#: ADMM (OSQP) stops after this many iterations (one convergence check) and the interior-point
#: method (PIQP, service/mpc/interior.py) solves the QP instead. A warm-started vehicle QP
#: converges within 5 iterations or hardly at all: of a swarm64 flight's 38,413 solves at a cap
#: of 25, 34,555 stopped at the first check, 102 at the next three and 3,756 ran into the cap
#: (2.2 s of the vehicles' 10.8 s, all of it spent before PIQP solved them anyway; forest: 6,188,
#: 102 and 912). PIQP takes 13-30 iterations whatever the QP and leaves OSQP the optimum's duals
#: to start the next tick from. swarm64 process W = 2, 5 against 25 (two rounds each, back to
#: back): tick median 42.7-48.4 -> 34.2-38.5 ms, p95 82.7-87.3 -> 54.2-65.6 ms, the workers' CPU
#: 53.0-59.5 -> 41.9-49.2 ms a tick (docs/distributed.md, eighth round).
AGENT_ADMM_MAX_ITER = 5
#: The centralized method's OSQP settings, but checking for convergence every 5 iterations
#: rather than 10: a vehicle's warm-started QP converges in a few tens of iterations, and a
#: check costs little next to the iterations it saves (swarm64: OSQP solve time -20 %). Its
#: absolute tolerance stays 1e-4: its speed box is met to the 0.1 % back-off
#: (layout.SPEED_BACKOFF) only at that tolerance. One vehicle's KKT system is small, so it is
#: always polished (polyhedral.POLISH_MAX_REFACTOR_S), with the relative tolerance the polish
#: allows (OSQP_EPS_REL_POLISHED): swarm64 process W = 2, 30 s, two pairs back to back, load
#: ~1.3: tick p95 141-154 -> 104-111 ms, max 422-433 -> 177-237 ms, the workers' CPU 89-98 ->
#: 66-70 ms a tick (docs/distributed.md, sixth round).
AGENT_OSQP_SETTINGS = {**OSQP_SETTINGS, "check_termination": 5, "eps_abs": 1e-4,
                       "eps_rel": OSQP_EPS_REL_POLISHED, "polishing": True,
                       "max_iter": AGENT_ADMM_MAX_ITER}
#: What the polish of a stopped ADMM iterate changes in AGENT_OSQP_SETTINGS (Agent._polish_
#: iterate): one more iteration, a termination test any iterate passes (so that OSQP polishes),
#: the polish's own refinement as it is. Whether the polished pair is flown is the KKT test's
#: call (optimality.is_optimal), not OSQP's. Over a forest flight, 499 of the 1,109 vehicle
#: QPs ADMM did not finish passed it (inputs within 3.3e-4 m/s^2 of PIQP's optimum), at about
#: 0.2 ms each against PIQP's 1.7 (docs/distributed.md, ninth round).
ITERATE_POLISH_SETTINGS = {"max_iter": 1, "check_termination": 1, "eps_abs": 1e3,
                           "eps_rel": 1e3}
#: An obstacle row keeps last tick's normals while the fresh ones are within this angle.
KEEP_OBSTACLE_DEG = 15.0


@dataclass(frozen=True, eq=False)
class Admm:
    """What one ADMM solve of a vehicle's QP gave (Agent._admm): OSQP's status, iterations,
    polish status (1: polished) and solution (None where there is none)."""

    status: str
    iterations: int
    polish: int
    x: np.ndarray | None


@dataclass(frozen=True, eq=False)
class AgentTick:
    """What one vehicle's solve receives (plain arrays: picklable for worker processes).

    ``xd`` (K + 1, 6) are the tracking targets (row K for the terminal weight); ``guess_u``
    (C, 3) / ``guess_x`` (K + 1, 6) the vehicle's shared prediction (its last plan shifted one
    step, re-propagated from ``x0``): warm start and linearisation point. ``neighbours`` are the
    indices of the vehicles within reach and ``neighbour_x`` (J, K + 1, 3) their shared predicted
    positions (row 0: where they are now). ``obstacles`` are the sensed ones within reach.
    ``inject_failure`` makes the primary solve fail (failure drills and tests).
    """

    index: int
    x0: np.ndarray
    u_prev: np.ndarray
    xd: np.ndarray
    guess_u: np.ndarray
    guess_x: np.ndarray
    separation: float
    neighbours: tuple[int, ...] = ()
    neighbour_x: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 3)))
    obstacles: tuple[Obstacle, ...] = ()
    inject_failure: bool = False
    #: (J, K): False where neighbour j's row at step s + 1 is redundant (corridor.cell_rows) or
    #: cannot bind (corridor.pair_rows_binding); None keeps every row.
    neighbour_rows: np.ndarray | None = None
    #: The Eq. 5 limits of this tick (a phase's speed limit); None: the agent's config's. They
    #: enter only the bounds l / u, so another phase flies the same built problem.
    limits: Limits | None = None
    #: Stable ids of ``obstacles`` (the coordinator's index in the obstacle list), so that an
    #: obstacle's rows keep their slot - and the solver its duals - from tick to tick; empty:
    #: their positions.
    obstacle_keys: tuple[int, ...] = ()
    #: (J, K, 3) unit normals from this vehicle toward neighbour j at steps 1..K, as the
    #: coordinator keeps them for the pair (the other end gets exactly the opposite ones);
    #: None: computed here from the predictions (corridor.pair_halfspaces).
    neighbour_n: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class AgentPlan:
    """One vehicle's answer: inputs (K, 3) and states (K + 1, 6), always finite.

    ``ok``: the primary solve succeeded; otherwise ``braked`` and the plan is the braking
    fallback (inside the corridor when ``status`` says so). ``slack`` is the largest avoidance
    slack (m) of the plan flown.
    """

    index: int
    ok: bool
    braked: bool
    status: str
    u: np.ndarray
    x: np.ndarray
    cost: float
    solve_time_s: float
    build_time_s: float
    iterations: int
    n_obstacle_terms: int
    n_pair_terms: int
    slack: float


class Agent:
    """The built QP of one vehicle; ``stage_scale`` multiplies the stage weight Q (consensus:
    twice the vehicle's degree, the diagonal block of the centralized Eq. 7 Hessian).

    ``solve(tick)`` solves one vehicle; engines hand a whole batch to :func:`solve_batch`, which
    does everything but the OSQP calls for all its vehicles at once."""

    def __init__(self, config: MPCConfig, a: np.ndarray, b: np.ndarray,
                 stage_scale: float = 1.0) -> None:
        self.config = config
        self.a, self.b = a, b
        q, r = stage_weights(config.weights)
        w = terminal_weight(a, b, config.weights)
        self.layout = Layout(1, config.horizon, config.control_horizon, a, b, config.dt)
        self.cost = TrackingCost(self.layout, stage_scale * q, r, w, "virtual", ())
        self._no_edges = np.zeros((config.horizon + 1, 0, 3))
        # Prediction matrices: x_s = A^s x0 + sum_{t < s} A^(s-1-t) B u_t.
        k = config.horizon
        powers = [np.eye(6)]
        for _ in range(k):
            powers.append(a @ powers[-1])
        self._phi = np.concatenate(powers)  # ((K + 1) 6, 6)
        self._gamma = np.zeros(((k + 1) * 6, k * 3))
        for s in range(1, k + 1):
            for t in range(s):
                self._gamma[6 * s: 6 * s + 6, 3 * t: 3 * t + 3] = powers[s - 1 - t] @ b
        # Where the vehicle can be at steps 1..K (corridor.reach_box): free response and
        # radii for a_max = 1, for leaving out the rows no plan can violate (solve_batch).
        self._reach_phi, self._reach_rho = reach_box(a, b, k)
        #: Vehicles with equal keys share one model and weights: a batch of them propagates
        #: and scores its plans in one product (solve_batch).
        self.model_key = hash((np.asarray(a, float).tobytes(), np.asarray(b, float).tobytes(),
                               float(stage_scale)))
        self._slots = 0
        # Which row (obstacle id o >= 0, neighbour j as -1 - j) holds which slot, and the
        # tick each slot last served: a row keeps its slot while it is in the tick (and comes
        # back to it after a pause), so its coefficients and duals stay in place.
        self._slot_of: dict[int, int] = {}
        self._key_of: list[int | None] = []
        self._used = np.zeros(0, dtype=np.int64)
        self._clock = 0
        self._obstacle_normals: dict[int, np.ndarray] = {}  # last tick's, by obstacle id
        self._solver: osqp.OSQP | None = None
        self._ext: Any = None
        self._p_full: sp.csr_matrix | None = None
        self._zero_duals = False
        #: OSQP setups so far (a grown slot pool or a reset): none should happen in flight.
        self.builds = 0
        #: Solves whose plan is OSQP's polished solution (AGENT_OSQP_SETTINGS).
        self.polished = 0
        #: Solves finished by the interior-point method (Agent._run).
        self.interior = 0
        #: Solves whose plan is the polish of the iterate ADMM stopped at (Agent._run).
        self.iterate_polished = 0
        self._iterate_settings: Any = None
        self.limits = config.limits
        self._box_lo, self._box_hi = self.layout.variable_bounds(config.limits)
        #: The QP may be solved in the vehicle's own frame, centred where it is (solve_batch).
        self.translation_invariant = translation_invariant(a)
        self._pos_rows = self.layout.pos_idx()[1:, 0].ravel()  # z indices of the positions
        self._vel_rows = self.layout.x_idx[1:, 0, 3:].ravel()  # ... and of the velocities

    def reset(self) -> None:
        """Forget the solver state; the next solve sets OSQP up afresh (slots are kept)."""
        self._solver = None
        self._ext = None

    def forget_duals(self) -> None:
        self._zero_duals = True

    def solve(self, tick: AgentTick) -> AgentPlan:
        """This vehicle's plan for ``tick`` (a batch of one)."""
        return solve_batch([self], [tick])[0]

    # ---------------------------------------------------------------- build
    def _build(self, slots: int) -> None:
        lay = self.layout
        k, nz = lay.k, lay.nz
        if slots > self._slots:
            self._key_of.extend([None] * (slots - self._slots))
            self._used = np.concatenate([self._used, np.zeros(slots - self._slots, np.int64)])
        self._slots = slots
        # One slack per slot (row), shared by its K steps: an L-infinity relaxation of the row,
        # which keeps the penalty exact with a smaller KKT system than one slack per step.
        n_s = slots
        self._nvar = nz + n_s
        rows, cols, vals, r0 = static_entries(lay)
        self._static_nnz = int(sum(len(v) for v in vals))
        self._row_dyn = lay.dynamics.shape[0]
        self._row_box = self._row_dyn + lay.nu
        self._row_half = r0
        if n_s:
            pos = lay.pos_idx()[1:, 0]  # (K, 3)
            half = r0 + np.arange(slots * k).reshape(slots, k)
            sig = np.broadcast_to(nz + np.arange(slots)[:, None, None], (slots, k, 1))
            cc = np.concatenate([np.broadcast_to(pos, (slots, k, 3)), sig], axis=-1)
            rows.append(np.repeat(half[..., None], 4, axis=-1).ravel())
            cols.append(cc.ravel())
            vals.append(np.ones(cc.size))
            r0 += slots * k
            rows.append(r0 + np.arange(n_s))
            cols.append(nz + np.arange(n_s))
            vals.append(np.ones(n_s))
            r0 += n_s
        self._row_slack = self._row_half + slots * k
        self._m = r0
        rows_a, cols_a = np.concatenate(rows), np.concatenate(cols)
        self._values = np.concatenate(vals).astype(float)
        self._perm, self._a_indices, self._a_indptr = csc_order(rows_a, cols_a, (r0, self._nvar))
        hess = (sp.block_diag([self.cost.hessian, SLACK_QUAD * sp.eye(n_s)], format="csc")
                if n_s else self.cost.hessian)
        a_mat = sp.csc_matrix((self._values[self._perm], self._a_indices, self._a_indptr),
                              shape=(r0, self._nvar))
        self._q_slack = np.full(n_s, SLACK_WEIGHT)
        # The bound and gradient vectors live with the problem; a tick writes only the entries
        # that move (the first dynamics block, the first jerk block, the avoidance rows, the
        # state targets), everything else is set here and when the limits change.
        self._lo = np.full(r0, -INF)
        self._hi = np.full(r0, INF)
        self._lo[: self._row_dyn] = 0.0
        self._hi[: self._row_dyn] = 0.0
        self._lo[self._row_half: self._row_slack] = -FAR_BOUND
        self._lo[self._row_slack:] = 0.0
        self._fill_limits()
        self._q = np.zeros(self._nvar)
        self._q[nz:] = self._q_slack
        self._z0 = np.zeros(self._nvar)
        self.builds += 1
        self._p_upper = sp.triu(hess, format="csc")
        self._p_full = sp.csr_matrix(hess)  # for the KKT test (_polish_iterate)
        solver = osqp.OSQP()
        solver.setup(P=self._p_upper, q=self._q, A=a_mat,
                     l=self._lo, u=self._hi, **AGENT_OSQP_SETTINGS)
        self._solver = solver
        # The extension object behind osqp's Python wrapper: its update / solve skip the
        # wrapper's copies, clipping and result namespace (~40 us a vehicle a tick). Where a
        # future osqp hides it, the public calls are used.
        ext = getattr(solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, f) for f in _EXT_CALLS) else None
        self._iterate_settings = (_settings_with(solver, ITERATE_POLISH_SETTINGS)
                                  if self._ext is not None else None)
        self._last_ax: np.ndarray | None = None

    def _fill_limits(self) -> None:
        """The rows of the problem's bound vectors that depend only on the limits."""
        step = self.limits.jerk_max * self.config.dt
        self._jerk_step = step
        self._lo[self._row_dyn: self._row_box] = -step
        self._hi[self._row_dyn: self._row_box] = step
        self._lo[self._row_box: self._row_half] = np.maximum(self._box_lo, -INF)
        self._hi[self._row_box: self._row_half] = np.minimum(self._box_hi, INF)
        # A finite position box is absolute: a tick solved in the vehicle's frame shifts it.
        self._pos_box = bool(np.any(np.isfinite(self._box_lo[self._pos_rows]))
                             or np.any(np.isfinite(self._box_hi[self._pos_rows])))

    def _set_limits(self, limits: Limits | None) -> Limits:
        """The tick's limits (the box bounds recomputed only when they change)."""
        lim = self.config.limits if limits is None else limits
        if lim != self.limits:
            self.limits = lim
            self._box_lo, self._box_hi = self.layout.variable_bounds(lim)
            if self._solver is not None:
                self._fill_limits()
        return lim

    # ---------------------------------------------------------------- slots
    def _assign(self, keys: np.ndarray) -> tuple[np.ndarray, bool]:
        """Slots (R,) of the rows ``keys`` and whether the pool changed size (a rebuild).

        The pool grows (doubling) when the rows outnumber it."""
        self._clock += 1
        clock = self._clock
        resized = False
        out = np.empty(len(keys), dtype=np.intp)
        missing: list[int] = []
        slot_of = self._slot_of
        used = self._used
        for r, key in enumerate(keys.tolist()):
            slot = slot_of.get(key)
            if slot is None:
                missing.append(r)
            else:
                out[r] = slot
                used[slot] = clock
        if missing:
            need = len(keys)
            if need > self._slots:
                resized = True
                new = grow_slots(self._slots, need)
                self._key_of.extend([None] * (new - self._slots))
                self._used = np.concatenate([self._used, np.zeros(new - self._slots, np.int64)])
                self._slots = new
            # The slots not serving this tick, longest unused first.
            free = np.flatnonzero(self._used != clock)
            free = free[np.argsort(self._used[free], kind="stable")]
            for r, slot in zip(missing, free.tolist(), strict=False):
                old = self._key_of[slot]
                if old is not None:
                    del slot_of[old]
                key = int(keys[r])
                self._key_of[slot] = key
                slot_of[key] = slot
                self._used[slot] = clock
                out[r] = slot
        return out, resized

    # ---------------------------------------------------------------- solve
    def _load(self, coef: np.ndarray, lows: np.ndarray, keys: np.ndarray, grad_x: np.ndarray,
              ax0: np.ndarray, u_prev: np.ndarray, centre: np.ndarray | None = None) -> float:
        """Write the tick's rows (R, K, 3) / (R, K), state gradient ``grad_x`` (K 6,), first
        dynamics right-hand side A x0 and first jerk block (against ``u_prev``) into the OSQP
        problem (built or grown as needed); returns the build time. ``centre`` (3,): the origin
        of the frame all of them are given in (the position box is shifted to it)."""
        lay = self.layout
        k = lay.k
        slots, grown = self._assign(keys)
        build = 0.0
        if self._solver is None or grown:
            t0 = time.perf_counter()
            self._build(max(self._slots, 1))
            build = time.perf_counter() - t0
        lo, hi = self._lo, self._hi
        lo[:6] = ax0
        hi[:6] = ax0
        r = self._row_dyn
        lo[r: r + 3] = u_prev - self._jerk_step
        hi[r: r + 3] = u_prev + self._jerk_step
        if self._pos_box:
            shift = np.zeros(3) if centre is None else centre
            at = self._row_box + self._pos_rows
            lo[at] = np.maximum(self._box_lo[self._pos_rows] - np.tile(shift, lay.k), -INF)
            hi[at] = np.minimum(self._box_hi[self._pos_rows] - np.tile(shift, lay.k), INF)
        half = lo[self._row_half: self._row_slack].reshape(self._slots, k)
        # A slot no row uses this tick never binds but stays an inequality: a row changing
        # kind (loose <-> inequality) makes OSQP refactor in update_data_vec, which a third of
        # forest's vehicle ticks did as rows came and went (0.6 ms a tick).
        half.fill(-FAR_BOUND)
        values = self._values
        if coef.shape[0]:
            block = values[self._static_nnz: self._static_nnz + self._slots * k * 4]
            # The slots no row of this tick uses keep their coefficients (inactive).
            block.reshape(self._slots, k, 4)[slots, :, :3] = coef
            half[slots] = lows
        q = self._q
        q[lay.nu: lay.nz] = grad_x
        ax = values[self._perm]
        moved = self._last_ax is None or not np.array_equal(ax, self._last_ax)
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(q=q, l=lo, u=hi)
            if moved:
                ext.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
        else:
            assert self._solver is not None
            if moved:
                self._solver.update(Ax=ax, q=q, l=lo, u=hi)
            else:
                self._solver.update(q=q, l=lo, u=hi)
        if moved:
            self._last_ax = ax
        return build

    def _run(self, xd: np.ndarray | None, z0: np.ndarray,
             brake: bool = False) -> tuple[bool, str, np.ndarray | None, int, float]:
        """One OSQP solve toward targets ``xd`` (K + 1, 6; None: the tick's, which _load has
        set with the rows) with the rows already set.

        Returns (ok, status, z or None, iterations, max slack). A braking solve accepts any
        finite solution (its slack is reported): it is the last resort before the plain braking
        plan, which respects no corridor at all."""
        solver = self._solver
        assert solver is not None
        q = self._q
        if xd is not None:
            q = np.concatenate([self.cost.gradient(xd[:, None], self._no_edges),
                                self._q_slack])
            solver.update(q=q)
        return self._finish(q, self._admm(z0), brake)

    def _admm(self, z0: np.ndarray) -> Admm:
        """ADMM (and OSQP's polish) from ``z0`` on the QP as loaded. Nothing but OSQP's own
        calls, which release the GIL: solve_batch runs the vehicles' ADMM phases on two threads."""
        solver = self._solver
        assert solver is not None
        ext = self._ext
        if ext is not None and not self._zero_duals:
            ext.warm_start(z0, None)
            ext.solve()
            info = ext.info
            out = Admm(str(info.status), int(info.iter), int(info.status_polish),
                       ext.solution.x)
        else:
            warm_start(solver, z0, self._m, self._zero_duals)
            res = solver.solve(raise_error=False)
            out = Admm(str(res.info.status), int(res.info.iter), int(res.info.status_polish),
                       res.x)
        self._zero_duals = False
        return out

    def _finish(self, q: np.ndarray, admm: Admm,
                brake: bool) -> tuple[bool, str, np.ndarray | None, int, float]:
        """_run's verdict on an ADMM solve (``q`` the gradient loaded): see _run."""
        solver = self._solver
        assert solver is not None
        ext = self._ext
        status_val, iters, polished, x = admm.status, admm.iterations, admm.polish, admm.x
        # "solved inaccurate" is what OSQP says when it runs out of iterations near a looser
        # tolerance: a plan up to 1 m/s^2 off, not one to fly.
        solved = status_val == "solved"
        if solved and polished == 1:
            self.polished += 1
        elif (not solved or x is None
              or float(np.max(np.abs(x[self._vel_rows]))) > self.limits.v_max):
            # ADMM ran out of iterations (AGENT_ADMM_MAX_ITER) or failed, or stopped unpolished
            # with a speed past v_max (its iterate meets the rows only to its tolerance, and
            # v_max is the pair argument's bound, corridor.py): the interior-point method
            # solves the same QP, in a time that hardly depends on it - unless the polish of
            # the iterate ADMM stopped at is the optimum, which is a fraction of that time.
            a_mat = self._a_matrix()
            polished_z = self._polish_iterate(q, a_mat)
            iters += 1 if ext is not None else 0  # the polish's one ADMM iteration
            sol = self._interior(q, a_mat) if polished_z is None else None
            if sol is None:
                self.iterate_polished += 1
                status_val, x, solved = f"{status_val}, its iterate polished", polished_z, True
            elif sol.solved:
                iters += sol.iterations
                self.interior += 1
                status_val, x, solved = f"{status_val}, finished by PIQP", sol.x, True
                # OSQP starts the next tick from the optimum's duals (a close problem).
                if ext is not None:
                    ext.warm_start(sol.x, sol.y)
                else:
                    solver.warm_start(x=sol.x, y=sol.y)
            else:
                # Neither solver's answer is to be flown: the caller brakes.
                iters += sol.iterations
                status_val, solved = f"{status_val}; PIQP {sol.status}", False
        status = f"osqp: {status_val}"
        z = np.array(x, dtype=float) if x is not None else None
        if z is None or not np.all(np.isfinite(z)) or (not solved and not brake):
            return False, status, None, iters, 0.0
        slack = float(np.max(z[self.layout.nz:], initial=0.0))
        if slack > SLACK_TOL and not brake:
            return False, f"{status}, corridor relaxed (max slack {slack:.3g} m)", None, \
                iters, slack
        return True, status, z, iters, slack

    def _a_matrix(self) -> sp.csc_matrix:
        """The constraint matrix as loaded."""
        assert self._last_ax is not None
        return sp.csc_matrix((self._last_ax, self._a_indices, self._a_indptr),
                             shape=(self._m, self._nvar))

    def _interior(self, q: np.ndarray, a_mat: sp.csc_matrix) -> InteriorSolution:
        """The interior-point solution of the QP as loaded (gradient ``q``, constraint matrix
        ``a_mat``: _a_matrix)."""
        return solve_interior(self._p_upper, q, a_mat, self._lo, self._hi, self._row_dyn,
                              loose=FAR_BOUND)

    def _polish_iterate(self, q: np.ndarray, a_mat: sp.csc_matrix) -> np.ndarray | None:
        """OSQP's polish of the iterate its last solve stopped at (ITERATE_POLISH_SETTINGS),
        if it is the optimum of the QP as loaded (gradient ``q``, constraint matrix ``a_mat``);
        None otherwise, and where the extension object is not at hand."""
        ext = self._ext
        if ext is None:  # the public calls only: no settings to swap (Agent._build)
            return None
        assert self._solver is not None and self._p_full is not None
        ext.update_settings(self._iterate_settings)
        try:
            ext.solve()
        finally:
            ext.update_settings(self._solver.settings)
        info = ext.info
        if str(info.status) != "solved" or info.status_polish != 1:
            return None
        z = np.array(ext.solution.x, dtype=float)
        y = np.asarray(ext.solution.y, dtype=float)
        if not is_optimal(self._p_full, q, a_mat, self._lo, self._hi, z, y):
            return None
        return z

    def _propagate(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (K + 1, 6) of inputs (K, 3) from x0: x = Phi x0 + Gamma u, one product."""
        states: np.ndarray = (self._phi @ x0 + self._gamma @ u.ravel()).reshape(-1, 6)
        return states


def _settings_with(solver: osqp.OSQP, changes: dict[str, Any]) -> Any:
    """A copy of ``solver``'s settings object with ``changes`` (for the extension object's
    update_settings: swapping two prepared objects costs nothing next to a solve)."""
    current = solver.settings
    out = type(current)()
    for name in dir(current):
        if name.startswith("_") or callable(getattr(current, name)):
            continue
        with contextlib.suppress(AttributeError, TypeError):  # the binding's read-only ones
            setattr(out, name, getattr(current, name))
    for name, value in changes.items():
        setattr(out, name, value)
    return out


#: What Agent uses of osqp's extension object (Agent._build).
_EXT_CALLS = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution",
              "update_settings")


def _stacked(name: str, arrays: Sequence[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    """The ticks' arrays ``name`` stacked (V, *shape); ValueError naming the field otherwise."""
    out = np.asarray([np.asarray(a, dtype=float) for a in arrays]) if arrays else None
    if out is None or out.shape[1:] != shape or out.dtype == object:
        got = sorted({np.shape(a) for a in arrays})
        raise ValueError(f"AgentTick.{name} must be {shape}, got {got}")
    return out


def obstacle_rows(obstacles: Sequence[Obstacle], owner: np.ndarray, pts: np.ndarray,
                  x0: np.ndarray, times: np.ndarray, inflated: float, *,
                  fast: bool = True) -> tuple[np.ndarray, np.ndarray, dict[int, int],
                                              np.ndarray, np.ndarray]:
    """The polyhedral method's half-spaces n . p >= h (h without the inflation) of the rows
    ``obstacles`` (R) of vehicles ``owner`` (R,) with shared predicted positions ``pts``
    (V, K, 3) and states ``x0`` (V, 6): the closest-point normal (geometry.obstacle_halfspaces),
    except at the steps where the prediction is within ``inflated`` of the obstacle, which take
    the vehicle's side_normal (the centralized QP's rule). The vertically unbounded cylinders
    (most of a forest) are computed for all rows of all vehicles at once (``fast``; False: the
    generic per-obstacle path for every row). Returns normals (R, K, 3), offsets (R, K), and for
    the batched rows their index ``{row: f}`` in the centres (F, K, 2) / radii (F,) returned."""
    n_rows, k = len(obstacles), times.shape[0]
    nrm = np.empty((n_rows, k, 3))
    off = np.empty((n_rows, k))
    quick = [r for r, ob in enumerate(obstacles) if fast and unbounded_cylinder(ob)]
    where = {r: f for f, r in enumerate(quick)}
    centre = np.zeros((0, k, 2))
    radius = np.zeros(0)
    if quick:
        cyl = [ob for r in quick if isinstance(ob := obstacles[r], Cylinder)]
        rows = np.array(quick)
        centre = np.array([c.center for c in cyl])[:, None, :] \
            + np.array([c.velocity for c in cyl])[:, None, :] * times[None, :, None]  # (F, K, 2)
        radius = np.array([c.radius for c in cyl])
        d = pts[owner[rows], :, :2] - centre
        dist = np.sqrt(np.einsum("fka,fka->fk", d, d))
        safe = dist > 1e-9
        fn = np.zeros((*d.shape[:2], 3))
        fn[..., :2] = d / np.where(safe, dist, 1.0)[..., None]
        fn[~safe] = (1.0, 0.0, 0.0)
        fo = np.einsum("fka,fka->fk", fn[..., :2], centre) + radius[:, None]
        inside = dist - radius[:, None] < inflated
        for f in np.flatnonzero(inside.any(axis=1)).tolist():
            side = side_normal(cyl[f], x0[owner[quick[f]]])
            fn[f, inside[f]] = side
            fo[f, inside[f]] = np.einsum("a,ka->k", side[:2], centre[f, inside[f]]) + radius[f]
        nrm[rows] = fn
        off[rows] = fo
    for r, ob in enumerate(obstacles):
        if r in where:
            continue
        p = pts[owner[r]]
        n_r, o_r = obstacle_halfspaces(ob, p, times)
        inside = predicted_clearance(ob, p, times) < inflated
        if np.any(inside):
            side = np.broadcast_to(side_normal(ob, x0[owner[r]]), (k, 3))
            n_r[inside] = side[inside]
            o_r[inside] = support(ob, side[inside], times[inside])
        nrm[r] = n_r
        off[r] = o_r
    return nrm, off, where, centre, radius


def _keep_obstacle_normals(agents: Sequence[Agent], obstacles: Sequence[Obstacle],
                           owner: np.ndarray, keys: Sequence[int], nrm: np.ndarray,
                           off: np.ndarray, times: np.ndarray, where: dict[int, int],
                           centre: np.ndarray, radius: np.ndarray) -> None:
    """Fly last tick's obstacle normals (in place in ``nrm`` / ``off``) for every vehicle all
    of whose fresh ones are within KEEP_OBSTACLE_DEG of them, so that its rows' coefficients,
    and with the kept pair normals its whole A, stay as they were and OSQP skips the
    refactorisation. Any half-space n . p >= max over the obstacle of n . w keeps it out, so a
    kept normal is as safe as a fresh one (a little more conservative). All or none per
    vehicle: once one must turn, the refactorisation is paid anyway and every row takes its
    fresh normal. Then every vehicle remembers the normals it flies."""
    n_rows = len(obstacles)
    v_n = len(agents)
    if n_rows:
        prev = [agents[v]._obstacle_normals.get(key)
                for v, key in zip(owner.tolist(), keys, strict=True)]
        has = np.array([p is not None for p in prev])
        if np.any(has):
            old = np.zeros_like(nrm)
            old[has] = np.stack([p for p in prev if p is not None])
            cos_keep = math.cos(math.radians(KEEP_OBSTACLE_DEG))
            close = (~np.any(old[..., 2], axis=1) & ~np.any(nrm[..., 2], axis=1)
                     & np.all(np.einsum("rka,rka->rk", old, nrm) >= cos_keep, axis=1))
            turned = np.bincount(owner[has & ~close], minlength=v_n)
            known = np.bincount(owner[has], minlength=v_n)
            use = has & ((known > 0) & (turned == 0))[owner]
            if np.any(use):
                nrm[use] = old[use]
                rows = np.flatnonzero(use)
                f_of = np.array([where.get(r, -1) for r in rows.tolist()], dtype=np.intp)
                cyl, f = rows[f_of >= 0], f_of[f_of >= 0]
                # Support of an unbounded cylinder, n . c(t) + radius, for all of them at once.
                off[cyl] = (np.einsum("rka,rka->rk", old[cyl, :, :2], centre[f])
                            + radius[f][:, None])
                for r in rows[f_of < 0].tolist():
                    off[r] = support(obstacles[r], old[r], times)
    starts = np.searchsorted(owner, np.arange(v_n + 1))
    for v, agent in enumerate(agents):
        lo, hi = int(starts[v]), int(starts[v + 1])
        agent._obstacle_normals = dict(zip(keys[lo:hi], nrm[lo:hi], strict=True))


def _neighbour_rows(tick: AgentTick, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle ``tick.index``'s buffered-Voronoi rows a . p >= lo (J, K, 3) / (J, K) against its
    neighbours: n . x_i <= n . (p_i + p_j) / 2 - d / 2 with the pair's normal n, as -n . x_i >=
    -h. With the coordinator's kept normals (``neighbour_n``) the other end computes exactly
    the negated row (p_i + p_j is the same sum at both ends); without, the normals come from
    the predictions (corridor.pair_halfspaces)."""
    n_j, k = len(tick.neighbours), pts.shape[0]
    other = tick.neighbour_x  # (J, K + 1, 3)
    if tick.neighbour_n is not None:
        nn = tick.neighbour_n
        h = 0.5 * np.einsum("jka,jka->jk", nn, pts[None] + other[:, 1:]) - 0.5 * tick.separation
        return -nn, -h
    first = np.array(tick.neighbours) > tick.index
    # Fallback normal, lower index -> higher one: from the current positions.
    fb = np.where(first[:, None], other[:, 0] - tick.x0[:3], tick.x0[:3] - other[:, 0])
    n, h = pair_halfspaces(np.broadcast_to(pts, (n_j, k, 3)).reshape(-1, 3),
                           other[:, 1:].reshape(-1, 3), tick.separation,
                           own_first=np.repeat(first, k), fallback=np.repeat(fb, k, axis=0))
    return -n.reshape(n_j, k, 3), -h.reshape(n_j, k)


def tick_rows(agents: Sequence[Agent], ticks: Sequence[AgentTick], pts: np.ndarray,
              x0: np.ndarray, times: np.ndarray, inflated: float,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every vehicle's avoidance rows a . p(s) >= lo of the batch, vehicle by vehicle (its
    obstacles in tick order, then its neighbours): coefficients (R, K, 3), lower bounds (R, K),
    owner (R,) (position in the batch), row keys (R,) (obstacle id, -1 - j for neighbour j) and
    the cell mask (R, K) (False where a neighbour row shapes no buffered Voronoi cell)."""
    k = times.shape[0]
    obstacles: list[Obstacle] = []
    o_owner: list[int] = []
    o_keys: list[int] = []
    for v, t in enumerate(ticks):
        obstacles.extend(t.obstacles)
        o_owner.extend([v] * len(t.obstacles))
        o_keys.extend(t.obstacle_keys or range(len(t.obstacles)))
    owner_o = np.array(o_owner, dtype=np.intp)
    nrm, off, where, centre, radius = obstacle_rows(obstacles, owner_o, pts, x0, times, inflated)
    if obstacles or any(a._obstacle_normals for a in agents):
        _keep_obstacle_normals(agents, obstacles, owner_o, o_keys, nrm, off, times, where,
                               centre, radius)
    n_coef: list[np.ndarray] = []
    n_low: list[np.ndarray] = []
    n_mask: list[np.ndarray] = []
    n_owner: list[int] = []
    n_keys: list[int] = []
    for v, t in enumerate(ticks):
        if not t.neighbours:
            continue
        c, lo = _neighbour_rows(t, pts[v])
        n_coef.append(c)
        n_low.append(lo)
        n_mask.append(np.ones((len(t.neighbours), k), dtype=bool) if t.neighbour_rows is None
                      else np.asarray(t.neighbour_rows, dtype=bool))
        n_owner.extend([v] * len(t.neighbours))
        n_keys.extend(-1 - j for j in t.neighbours)
    coef = np.concatenate([nrm, *n_coef]) if n_coef else nrm
    lows = np.concatenate([off + inflated, *n_low]) if n_low else off + inflated
    mask = np.concatenate([np.ones((len(obstacles), k), dtype=bool), *n_mask])
    owner = np.concatenate([owner_o, np.array(n_owner, dtype=np.intp)])
    keys = np.array([*o_keys, *n_keys], dtype=np.int64)
    order = np.argsort(owner, kind="stable")  # per vehicle: its obstacles, then its neighbours
    return coef[order], lows[order], owner[order], keys[order], mask[order]


def _admm_all(agents: Sequence[Agent], which: Sequence[int], own: np.ndarray,
              pool: Executor | None) -> dict[int, Admm]:
    """The ADMM phase of the vehicles ``which`` (each one's time added to ``own``): with a
    ``pool``, every other one on its thread while this thread solves the rest (forest: 2.0-2.1
    ms a tick against 3.1-3.4 on one thread)."""
    def run(part: Sequence[int]) -> list[tuple[int, Admm, float]]:
        out = []
        for v in part:
            t0 = time.perf_counter()
            out.append((v, agents[v]._admm(agents[v]._z0), time.perf_counter() - t0))
        return out

    if pool is None or len(which) < 2:
        done = run(which)
    else:
        helper = pool.submit(run, which[1::2])
        try:
            done = run(which[0::2])
        except BaseException:
            wait([helper])  # its agents are not touched again before it is done with them
            raise
        done += helper.result()
    for v, _, dt in done:
        own[v] += dt
    return {v: result for v, result, _ in done}


def solve_batch(agents: Sequence[Agent], ticks: Sequence[AgentTick],
                pool: Executor | None = None) -> list[AgentPlan]:
    """The plans of ``ticks`` (one per agent, in order), every vehicle's QP solved on its own.

    Only the OSQP calls and the slot bookkeeping run vehicle by vehicle; the rows (obstacles,
    neighbours), leaving out the rows no plan can violate, the gradients, the projection of the
    inputs, the propagation and the costs run for the whole batch at once. With a ``pool`` (one
    thread: the local engine's), the vehicles' ADMM solves - OSQP's own calls, which release the
    GIL - run every other one on its thread while this one solves the rest: loading the rows
    before and judging the solves after stay on this thread, in vehicle order. A vehicle's
    ``solve_time_s`` is its own part plus its share of the batch's common part.

    Rows that no plan of this tick can violate are dropped: every plan from x0 with its inputs
    in the box lies, at step s, within a_max rho_a(s) per axis of the free response A^s x0
    (corridor.reach_box, exact for the vehicle's own model), so a row a . p >= lo holds for
    every plan where a . [A^s x0] - sum_a |a_a| a_max rho_a(s) >= lo (corridor.possibly_binding):
    that step needs no constraint (a never-binding bound), and a row all of whose steps pass is
    dropped. Nothing is confined (a trust region, as the centralized selection.py uses, would
    drop more rows but slowed the consensus formation of case1 down to twice its formation
    error).
    """
    if len(agents) != len(ticks):
        raise ValueError(f"solve_batch: {len(agents)} agents for {len(ticks)} ticks")
    v_n = len(ticks)
    if not v_n:
        return []
    t_start = time.perf_counter()
    cfg = agents[0].config
    lay = agents[0].layout
    k, c, nu, nz = lay.k, lay.c, lay.nu, lay.nz
    x0 = _stacked("x0", [t.x0 for t in ticks], (6,))
    u_prev = _stacked("u_prev", [t.u_prev for t in ticks], (3,))
    xd = _stacked("xd", [t.xd for t in ticks], (k + 1, 6))
    guess_u = _stacked("guess_u", [t.guess_u for t in ticks], (c, 3))
    guess_x = _stacked("guess_x", [t.guess_x for t in ticks], (k + 1, 6))
    lims = [a._set_limits(t.limits) for a, t in zip(agents, ticks, strict=True)]
    a_max = np.array([lim.a_max for lim in lims])
    u_prev = np.clip(u_prev, -a_max[:, None], a_max[:, None])
    ap = cfg.avoidance_params
    times = cfg.dt * np.arange(1, k + 1)
    pts = guess_x[:, 1:, :3]
    coef, lows, owner, keys, mask = tick_rows(agents, ticks, pts, x0, times,
                                              ap.r_drone + ap.margin)
    same = all(a.model_key == agents[0].model_key for a in agents)
    if coef.shape[0]:
        if same:
            centre = np.einsum("kaj,vj->vka", agents[0]._reach_phi, x0)
            radius = a_max[:, None, None] * agents[0]._reach_rho
        else:
            centre = np.einsum("vkaj,vj->vka", np.stack([a._reach_phi for a in agents]), x0)
            radius = a_max[:, None, None] * np.stack([a._reach_rho for a in agents])
        keep = possibly_binding(coef, lows, centre[owner], radius[owner]) & mask
        rows = np.any(keep, axis=1)
        # A step of a kept row that needs no constraint gets a bound that never binds rather
        # than -inf: OSQP gives loose rows (both bounds infinite) another step size than
        # inequalities, and a row that changes kind refactors the KKT system - which the
        # steps leaving and entering this selection did on 93 % of the vehicle ticks
        # (swarm64). For the same reason a slot without a row is never loose either
        # (Agent._load: -FAR_BOUND, as a fresh build has it).
        coef, lows = coef[rows], np.where(keep, lows, -FAR_BOUND)[rows]
        owner, keys = owner[rows], keys[rows]
    # Each QP is solved in its vehicle's own frame, centred where the vehicle is now. OSQP meets
    # a row only to eps_abs + eps_rel |A z|, and in the fleet frame |A z| is the vehicle's
    # distance from the frame's origin: 120 m out, the slacks' sigma >= 0 rows alone were off
    # by 1.2 cm, over SLACK_TOL, and every vehicle of a 315 m line past that distance "failed"
    # its corridor on rows it cleared by metres (live swarm64 take-off). Centred, |A z| is the
    # horizon's reach and the neighbours' distances. Rows, targets, x0 and the warm start move
    # with the frame; the inputs, which are all the batch keeps of a solution, do not.
    centre = np.where(np.array([a.translation_invariant for a in agents])[:, None],
                      x0[:, :3], 0.0)  # (V, 3)
    if coef.shape[0]:
        lows = np.where(lows > -FAR_BOUND,
                        lows - np.einsum("rka,ra->rk", coef, centre[owner]), lows)
    x0_c = x0.copy()
    x0_c[:, :3] -= centre
    xd_c = xd.copy()
    xd_c[..., :3] -= centre[:, None]
    guess_c = guess_x.copy()
    guess_c[..., :3] -= centre[:, None]
    starts = np.searchsorted(owner, np.arange(v_n + 1)).tolist()
    # Gradients of the tracking cost (Eq. 6 toward xd) and A x0, for all at once.
    q_st = np.stack([a.cost.q for a in agents])
    w_t = np.stack([a.cost.w for a in agents])
    grad = np.empty((v_n, k, 6))
    grad[:, :-1] = -2.0 * np.einsum("vsj,vij->vsi", xd_c[:, 1:-1], q_st)
    grad[:, -1] = -2.0 * np.einsum("vj,vij->vi", xd_c[:, -1], w_t)
    grad_x = grad.reshape(v_n, -1)
    ax0 = np.einsum("vij,vj->vi", np.stack([a.a for a in agents]), x0_c)
    common = time.perf_counter() - t_start
    own = np.zeros(v_n)
    solutions: list[np.ndarray | None] = []
    outcome: list[tuple[bool, str, int, float, float]] = []
    builds = np.zeros(v_n)
    for v, agent in enumerate(agents):
        t0 = time.perf_counter()
        lo, hi = starts[v], starts[v + 1]
        builds[v] = agent._load(coef[lo:hi], lows[lo:hi], keys[lo:hi], grad_x[v], ax0[v],
                                u_prev[v], centre[v])
        z0 = agent._z0
        z0[:nu] = guess_u[v].ravel()
        z0[nu:nz] = guess_c[v, 1:].ravel()
        z0[nz:] = 0.0
        own[v] = time.perf_counter() - t0
    solving = [v for v, tick in enumerate(ticks) if not tick.inject_failure]
    admm = _admm_all(agents, solving, own, pool)
    for v, (agent, tick) in enumerate(zip(agents, ticks, strict=True)):
        t0 = time.perf_counter()
        build = float(builds[v])
        if tick.inject_failure:
            ok, status, z, iters, slack = False, "injected failure", None, 0, 0.0
        else:
            ok, status, z, iters, slack = agent._finish(agent._q, admm[v], False)
        if not ok:
            # Braking has other targets but the same feasible set: the same rows hold.
            u_b, x_b = braking_plan(x0_c[v:v + 1], lims[v], cfg.dt, k)
            z0 = np.concatenate([lay.pack(u_b[:c], x_b), np.zeros(agent._nvar - nz)])
            _, b_status, b_z, b_iters, b_slack = agent._run(x_b[:, 0], z0, brake=True)
            iters += b_iters
            if b_z is not None:
                z, slack = b_z, b_slack
                status = f"{status}; braking in its corridor ({b_status}, slack {b_slack:.3g} m)"
            else:
                z = None
                status = f"{status}; braking plan ({b_status})"
        solutions.append(z)
        outcome.append((ok, status, iters, slack, build))
        own[v] += time.perf_counter() - t0
    t_post = time.perf_counter()
    u = _inputs(solutions, u_prev, lims, x0, cfg.dt, lay)  # (V, K, 3)
    if same:
        a0 = agents[0]
        x = (x0 @ a0._phi.T + u.reshape(v_n, -1) @ a0._gamma.T).reshape(v_n, k + 1, 6)
    else:
        x = np.stack([a._propagate(x0[v], u[v]) for v, a in enumerate(agents)])
    err = x - xd
    cost = (np.einsum("vsi,vij,vsj->v", err[:, :-1], q_st, err[:, :-1])
            + np.einsum("vi,vij,vj->v", err[:, -1], w_t, err[:, -1])
            + np.einsum("vsi,vij,vsj->v", u, np.stack([a.cost.r for a in agents]), u))
    share = (common + time.perf_counter() - t_post) / v_n
    plans = []
    for v, tick in enumerate(ticks):
        ok, status, iters, slack, build = outcome[v]
        cv = float(cost[v])
        plans.append(AgentPlan(
            index=tick.index, ok=ok, braked=not ok, status=status, u=u[v], x=x[v],
            cost=cv if math.isfinite(cv) else math.inf, solve_time_s=float(own[v] + share),
            build_time_s=build, iterations=iters, n_obstacle_terms=len(tick.obstacles),
            n_pair_terms=len(tick.neighbours),
            slack=slack if solutions[v] is not None else math.nan,
        ))
    return plans


def _inputs(solutions: Sequence[np.ndarray | None], u_prev: np.ndarray, lims: Sequence[Limits],
            x0: np.ndarray, dt: float, lay: Layout) -> np.ndarray:
    """Applied inputs (V, K, 3): each solution's input blocks projected into the box and the
    jerk limit (solver tolerance), held after C; the plain braking plan without a solution."""
    v_n = len(solutions)
    out = np.empty((v_n, lay.k, 3))
    solved = [v for v, z in enumerate(solutions) if z is not None]
    if solved:
        blocks = np.stack([solutions[v][: lay.nu].reshape(lay.c, 3)  # type: ignore[index]
                           for v in solved], axis=1)  # (C, S, 3)
        if all(lims[v] == lims[solved[0]] for v in solved):
            proj = project_inputs(blocks, u_prev[solved], lims[solved[0]], dt)
        else:
            proj = np.stack([project_inputs(blocks[:, s: s + 1], u_prev[v: v + 1], lims[v], dt)
                             [:, 0] for s, v in enumerate(solved)], axis=1)
        out[solved] = proj[lay.hold].swapaxes(0, 1)
    for v, z in enumerate(solutions):
        if z is None:
            out[v] = braking_plan(x0[v: v + 1], lims[v], dt, lay.k)[0][:, 0]
    return out
