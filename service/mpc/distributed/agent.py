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

Rows that no plan of the tick can violate are left out (:meth:`Agent._select`), mostly the
early steps, where the plan cannot move far from the prediction.

Both kinds share one pool of row slots (one slot = K rows), reserved by doubling and inactive with
lo = -inf, so that per tick only q, l, u and the slot coefficients change (OSQP ``update``); a
tick whose coefficients did not move skips the KKT refactorisation. To make that the common
case, a row keeps its slot from tick to tick (by obstacle id / neighbour index), a pair keeps
its separating normals while they turn less than KEEP_PAIR_DEG (the coordinator's choice, so
that both ends agree, controller.py) and the obstacle rows theirs while all turn less than
KEEP_OBSTACLE_DEG. Each slot owns one slack (shared by its K steps: the L-infinity violation of
the row) with the centralized method's exact L1 weight; a solution leaning on more than
SLACK_TOL of it is a failure (the last resort is reported, never hidden).

The Eq. 5 limits may differ per tick (``AgentTick.limits``: a phase's speed limit): they enter
only the bounds, so one built problem serves every phase of a mission.

A failed solve brakes *inside the corridor*: the same QP (same rows) re-solved toward the
braking plan's states, so that the vehicle slows down without leaving its own half-spaces - which
is what its neighbours rely on. Only if that fails too does it fly the plain braking plan.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp

from ..avoidance.geometry import obstacle_halfspaces, predicted_clearance, side_normal, support
from ..avoidance.polyhedral import (
    INF,
    OSQP_SETTINGS,
    SLACK_QUAD,
    SLACK_TOL,
    SLACK_WEIGHT,
    csc_order,
    static_entries,
    update_rows,
    warm_start,
)
from ..avoidance.selection import grow_slots
from ..config import Limits, MPCConfig
from ..controller import project_inputs
from ..cost import TrackingCost
from ..fallback import braking_plan
from ..layout import Layout
from ..obstacles import Cylinder, Obstacle
from ..terminal import stage_weights, terminal_weight
from .corridor import pair_halfspaces

__all__ = ["Agent", "AgentPlan", "AgentTick"]

ROOT3 = math.sqrt(3.0)
#: The centralized method's OSQP settings, but checking for convergence every 5 iterations
#: rather than 10: a vehicle's warm-started QP converges in a few tens of iterations, and a
#: check costs little next to the iterations it saves (swarm64: OSQP solve time -20 %).
AGENT_OSQP_SETTINGS = {**OSQP_SETTINGS, "check_termination": 5}
#: An obstacle row keeps last tick's normals while the fresh ones are within this angle.
KEEP_OBSTACLE_DEG = 15.0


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
    #: (J, K): False where neighbour j's row at step s + 1 is redundant (corridor.cell_neighbours);
    #: None keeps every row.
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
    twice the vehicle's degree, the diagonal block of the centralized Eq. 7 Hessian)."""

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
        self._zero_duals = False
        #: OSQP setups so far (a grown slot pool or a reset): none should happen in flight.
        self.builds = 0
        self.limits = config.limits
        self._box_lo, self._box_hi = self.layout.variable_bounds(config.limits)

    def reset(self) -> None:
        """Forget the solver state; the next solve sets OSQP up afresh (slots are kept)."""
        self._solver = None

    def forget_duals(self) -> None:
        self._zero_duals = True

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
        self.builds += 1
        solver = osqp.OSQP()
        solver.setup(P=sp.triu(hess, format="csc"), q=np.zeros(self._nvar), A=a_mat,
                     l=np.full(r0, -INF), u=np.full(r0, INF), **AGENT_OSQP_SETTINGS)
        self._solver = solver
        self._last_ax: np.ndarray | None = None

    # ---------------------------------------------------------------- rows
    def _rows(self, tick: AgentTick) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients (R, K, 3) and lower bounds (R, K) of the tick's half-space rows."""
        cfg = self.config
        ap = cfg.avoidance_params
        k = cfg.horizon
        times = cfg.dt * np.arange(1, k + 1)
        pts = tick.guess_x[1:, :3]
        fast_c, fast_o = self._cylinder_rows(tick, pts, times)
        coef: list[np.ndarray] = []
        offs: list[np.ndarray] = []
        for ob, fc, fo in zip(tick.obstacles, fast_c, fast_o, strict=True):
            if fc is not None and fo is not None:
                coef.append(fc)
                offs.append(fo)
                continue
            nrm, off = obstacle_halfspaces(ob, pts, times)
            inside = predicted_clearance(ob, pts, times) < ap.r_drone + ap.margin
            if np.any(inside):
                side = np.broadcast_to(side_normal(ob, tick.x0), (k, 3))
                nrm[inside] = side[inside]
                off[inside] = support(ob, side[inside], times[inside])
            coef.append(nrm)
            offs.append(off)
        if coef:
            self._keep_normals(tick, coef, offs, times)
        out_c = np.stack(coef) if coef else np.zeros((0, k, 3))
        out_l = np.stack(offs) + (ap.r_drone + ap.margin) if offs else np.zeros((0, k))
        n_j = len(tick.neighbours)
        if n_j and tick.neighbour_n is not None:
            # i: n . x_i <= n . (p_i + p_j) / 2 - d / 2 with the pair's kept normal; j computes
            # exactly the negated row (p_i + p_j is the same sum at both ends).
            nn = tick.neighbour_n
            h = 0.5 * np.einsum("jka,jka->jk", nn, pts[None] + tick.neighbour_x[:, 1:]) \
                - 0.5 * tick.separation
            out_c = np.concatenate([out_c, -nn])
            out_l = np.concatenate([out_l, -h])
        elif n_j:
            first = np.array(tick.neighbours) > tick.index
            other = tick.neighbour_x  # (J, K + 1, 3)
            # Fallback normal, lower index -> higher one: from the current positions.
            fb = np.where(first[:, None], other[:, 0] - tick.x0[:3], tick.x0[:3] - other[:, 0])
            n, h = pair_halfspaces(np.broadcast_to(pts, (n_j, k, 3)).reshape(-1, 3),
                                   other[:, 1:].reshape(-1, 3), tick.separation,
                                   own_first=np.repeat(first, k),
                                   fallback=np.repeat(fb, k, axis=0))
            # n . p <= h  as  -n . p >= -h
            out_c = np.concatenate([out_c, -n.reshape(n_j, k, 3)])
            out_l = np.concatenate([out_l, -h.reshape(n_j, k)])
        return out_c, out_l

    def _cylinder_rows(self, tick: AgentTick, pts: np.ndarray, times: np.ndarray,
                       ) -> tuple[list[np.ndarray | None], list[np.ndarray | None]]:
        """The rows of the vertically unbounded cylinders among the tick's obstacles (most of a
        forest), all at once: the same normals and offsets as obstacle_halfspaces and the same
        "inside" rule as the loop in _rows, without a Python call per obstacle. Returns the
        lists of coefficients (K, 3) and offsets (K,) by obstacle, None for the others."""
        obs = tick.obstacles
        coef: list[np.ndarray | None] = [None] * len(obs)
        offs: list[np.ndarray | None] = [None] * len(obs)
        fast = [r for r, ob in enumerate(obs) if isinstance(ob, Cylinder)
                and math.isinf(ob.z_min) and math.isinf(ob.z_max)]
        if not fast:
            return coef, offs
        cyl = [ob for ob in obs if isinstance(ob, Cylinder)
               and math.isinf(ob.z_min) and math.isinf(ob.z_max)]
        ap = self.config.avoidance_params
        centre = np.array([c.center for c in cyl])[:, None, :] \
            + np.array([c.velocity for c in cyl])[:, None, :] * times[None, :, None]  # (F, K, 2)
        radius = np.array([c.radius for c in cyl])[:, None]
        d = pts[None, :, :2] - centre
        dist = np.sqrt(np.einsum("fka,fka->fk", d, d))
        safe = dist > 1e-9
        nrm = np.zeros((*d.shape[:2], 3))
        nrm[..., :2] = d / np.where(safe, dist, 1.0)[..., None]
        nrm[~safe] = (1.0, 0.0, 0.0)
        off = np.einsum("fka,fka->fk", nrm[..., :2], centre) + radius
        inside = dist - radius < ap.r_drone + ap.margin
        for f in np.flatnonzero(inside.any(axis=1)).tolist():
            side = side_normal(cyl[f], tick.x0)
            nrm[f, inside[f]] = side
            off[f, inside[f]] = np.einsum("a,ka->k", side[:2], centre[f, inside[f]]) \
                + radius[f]
        for f, r in enumerate(fast):
            coef[r], offs[r] = nrm[f], off[f]
        return coef, offs

    def _keep_normals(self, tick: AgentTick, coef: list[np.ndarray], offs: list[np.ndarray],
                      times: np.ndarray) -> None:
        """Fly last tick's obstacle normals (in place of ``coef`` / ``offs``) while every fresh
        one is within KEEP_OBSTACLE_DEG of them, so that the rows' coefficients, and with the
        kept pair normals the whole A, stay as they were and OSQP skips the refactorisation.
        Any half-space n . p >= max over the obstacle of n . w keeps it out, so a kept normal
        is as safe as a fresh one (a little more conservative). All or none: once one must
        turn, the refactorisation is paid anyway and every row takes its fresh normal."""
        keys = tick.obstacle_keys or tuple(range(len(tick.obstacles)))
        cos_keep = math.cos(math.radians(KEEP_OBSTACLE_DEG))
        kept = self._obstacle_normals
        prev = [kept.get(key) for key in keys]
        if any(p is not None for p in prev) and all(
                p is None or (not np.any(p[:, 2]) and not np.any(c[:, 2])
                              and bool(np.all(np.einsum("ka,ka->k", p, c) >= cos_keep)))
                for p, c in zip(prev, coef, strict=True)):
            for r, (p, ob) in enumerate(zip(prev, tick.obstacles, strict=True)):
                if p is not None:
                    coef[r] = p
                    offs[r] = support(ob, p, times)
        self._obstacle_normals = dict(zip(keys, coef, strict=True))

    @staticmethod
    def _keys(tick: AgentTick) -> np.ndarray:
        """Ids (R,) of the rows of :meth:`_rows`: obstacle ids, then -1 - j per neighbour j."""
        okeys = tick.obstacle_keys or tuple(range(len(tick.obstacles)))
        return np.array([*okeys, *(-1 - j for j in tick.neighbours)], dtype=np.int64)

    def _assign(self, keys: np.ndarray) -> tuple[np.ndarray, bool]:
        """Slots (R,) of the rows ``keys`` and whether the pool changed size (a rebuild).

        The pool grows (doubling) when the rows outnumber it."""
        self._clock += 1
        resized = False
        out = np.empty(len(keys), dtype=np.intp)
        missing: list[int] = []
        for r, key in enumerate(keys.tolist()):
            slot = self._slot_of.get(key)
            if slot is None:
                missing.append(r)
            else:
                out[r] = slot
                self._used[slot] = self._clock
        if missing:
            need = len(keys)
            if need > self._slots:
                resized = True
                new = grow_slots(self._slots, need)
                self._key_of.extend([None] * (new - self._slots))
                self._used = np.concatenate([self._used, np.zeros(new - self._slots, np.int64)])
                self._slots = new
            # The slots not serving this tick, longest unused first.
            free = np.flatnonzero(self._used != self._clock)
            free = free[np.argsort(self._used[free], kind="stable")]
            for r, slot in zip(missing, free.tolist(), strict=False):
                old = self._key_of[slot]
                if old is not None:
                    del self._slot_of[old]
                key = int(keys[r])
                self._key_of[slot] = key
                self._slot_of[key] = slot
                self._used[slot] = self._clock
                out[r] = slot
        return out, resized

    def _select(self, tick: AgentTick, coef: np.ndarray,
                lows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Drop the rows that no plan of this tick can violate.

        The prediction is itself a plan from x0 with inputs in the box, and any two such plans
        differ per axis at t_s = s dt by at most dev_s = min(a_max t_s^2, 2 v_max t_s) (inputs
        and speeds are boxed). A row a . p >= lo (|a| = 1) therefore holds for every plan once
        a . guess - lo > sqrt(3) dev_s: its step needs no row (lo = -inf), and a row all of
        whose steps pass is dropped. Nothing is confined (a trust region, as the centralized
        selection.py uses, would drop more rows but slowed the consensus formation of case1
        down to twice its formation error). Returns the kept rows.
        """
        keys = self._keys(tick)
        if not coef.shape[0]:
            return coef, lows, keys
        cfg = self.config
        lim = self.limits
        times = cfg.dt * np.arange(1, cfg.horizon + 1)
        gap = np.einsum("rka,ka->rk", coef, tick.guess_x[1:, :3]) - lows  # >= 0: guess passes
        dev = np.minimum(lim.a_max * times**2, 2.0 * lim.v_max * times)
        keep = self._cell_rows(tick, gap < ROOT3 * dev[None, :] + 1e-9)
        if np.all(keep):
            return coef, lows, keys
        rows = np.any(keep, axis=1)
        return coef[rows], np.where(keep, lows, -INF)[rows], keys[rows]

    @staticmethod
    def _cell_rows(tick: AgentTick, keep: np.ndarray) -> np.ndarray:
        """``keep`` (R, K) with the redundant neighbour rows (the last J) switched off."""
        mask = tick.neighbour_rows
        if mask is None or not len(tick.neighbours):
            return keep
        keep[-len(tick.neighbours):] &= mask
        return keep

    # ---------------------------------------------------------------- solve
    def _load(self, tick: AgentTick, coef: np.ndarray, lows: np.ndarray,
              keys: np.ndarray) -> float:
        """Write the tick's bounds and rows into the OSQP problem (built or grown as needed);
        returns the build time."""
        lay = self.layout
        k = lay.k
        n_rows = coef.shape[0]
        slots, grown = self._assign(keys)
        build = 0.0
        if self._solver is None or grown:
            t0 = time.perf_counter()
            self._build(max(self._slots, 1))
            build = time.perf_counter() - t0
        assert self._solver is not None
        lo = np.full(self._m, -INF)
        hi = np.full(self._m, INF)
        rhs = lay.dynamics_rhs(tick.x0.reshape(1, 6))
        lo[: self._row_dyn] = rhs
        hi[: self._row_dyn] = rhs
        jl, jh = lay.jerk_bounds(self._u_prev, self.limits)
        lo[self._row_dyn: self._row_box] = jl
        hi[self._row_dyn: self._row_box] = jh
        lo[self._row_box: self._row_half] = np.maximum(self._box_lo, -INF)
        hi[self._row_box: self._row_half] = np.minimum(self._box_hi, INF)
        values = self._values
        if n_rows:
            block = values[self._static_nnz: self._static_nnz + self._slots * k * 4]
            block = block.reshape(self._slots, k, 4)
            # The slots no row of this tick uses keep their coefficients (inactive).
            block[slots, :, :3] = coef
            bounds = np.full((self._slots, k), -INF)
            bounds[slots] = lows
            lo[self._row_half: self._row_slack] = bounds.ravel()
        lo[self._row_slack:] = 0.0
        q = np.concatenate([self.cost.gradient(tick.xd[:, None], self._no_edges), self._q_slack])
        self._last_ax = update_rows(self._solver, values[self._perm], self._last_ax, l=lo, u=hi,
                                    q=q)
        return build

    def _set_limits(self, limits: Limits | None) -> Limits:
        """The tick's limits (the box bounds recomputed only when they change)."""
        lim = self.config.limits if limits is None else limits
        if lim != self.limits:
            self.limits = lim
            self._box_lo, self._box_hi = self.layout.variable_bounds(lim)
        return lim

    def solve(self, tick: AgentTick) -> AgentPlan:
        t_start = time.perf_counter()
        cfg = self.config
        lay = self.layout
        k, nz = lay.k, lay.nz
        lim = self._set_limits(tick.limits)
        x0 = tick.x0.reshape(1, 6)
        u_prev = np.clip(tick.u_prev.reshape(1, 3), -lim.a_max, lim.a_max)
        self._u_prev = u_prev
        coef, lows, keys = self._select(tick, *self._rows(tick))
        build = self._load(tick, coef, lows, keys)
        n_obs = len(tick.obstacles)
        if tick.inject_failure:
            ok, status, z, iters, slack = False, "injected failure", None, 0, 0.0
        else:
            z0 = np.concatenate([lay.pack(tick.guess_u.reshape(-1, 1, 3),
                                          tick.guess_x.reshape(-1, 1, 6)),
                                 np.zeros(self._nvar - nz)])
            ok, status, z, iters, slack = self._run(None, z0)  # q set by _load
        braked = not ok
        if braked:
            # Braking has other targets but the same feasible set: the same rows hold.
            u_b, x_b = braking_plan(x0, lim, cfg.dt, k)
            z0 = np.concatenate([lay.pack(u_b[: lay.c], x_b), np.zeros(self._nvar - nz)])
            _, b_status, b_z, b_iters, b_slack = self._run(x_b[:, 0], z0, brake=True)
            iters += b_iters
            if b_z is not None:
                z, slack = b_z, b_slack
                status = f"{status}; braking in its corridor ({b_status}, slack {b_slack:.3g} m)"
            else:
                z = None
                status = f"{status}; braking plan ({b_status})"
        if z is not None:
            blocks = project_inputs(z[: lay.nu].reshape(lay.c, 1, 3), u_prev, lim, cfg.dt)
            u = blocks[lay.hold, 0]
        else:
            u = braking_plan(x0, lim, cfg.dt, k)[0][:, 0]
            slack = math.nan
        x = self._propagate(tick.x0, u)
        cost = self.cost.value(x[:, None], u[:, None], tick.xd[:, None], self._no_edges)
        return AgentPlan(
            index=tick.index, ok=ok, braked=braked, status=status, u=u, x=x,
            cost=float(cost) if math.isfinite(cost) else math.inf,
            solve_time_s=time.perf_counter() - t_start, build_time_s=build, iterations=iters,
            n_obstacle_terms=n_obs, n_pair_terms=len(tick.neighbours), slack=slack,
        )

    def _run(self, xd: np.ndarray | None, z0: np.ndarray,
             brake: bool = False) -> tuple[bool, str, np.ndarray | None, int, float]:
        """One OSQP solve toward targets ``xd`` (K + 1, 6; None: the tick's, which _load has
        set with the rows) with the rows already set.

        Returns (ok, status, z or None, iterations, max slack). A braking solve accepts any
        finite solution (its slack is reported): it is the last resort before the plain braking
        plan, which respects no corridor at all."""
        solver = self._solver
        assert solver is not None
        if xd is not None:
            q = np.concatenate([self.cost.gradient(xd[:, None], self._no_edges),
                                self._q_slack])
            solver.update(q=q)
        warm_start(solver, z0, self._m, self._zero_duals)
        self._zero_duals = False
        res = solver.solve(raise_error=False)
        status = f"osqp: {res.info.status}"
        z = np.asarray(res.x, dtype=float) if res.x is not None else None
        solved = str(res.info.status) in ("solved", "solved inaccurate")
        if z is None or not np.all(np.isfinite(z)) or (not solved and not brake):
            return False, status, None, int(res.info.iter), 0.0
        slack = float(np.max(z[self.layout.nz:], initial=0.0))
        if slack > SLACK_TOL and not brake:
            return False, f"{status}, corridor relaxed (max slack {slack:.3g} m)", None, \
                int(res.info.iter), slack
        return True, status, z, int(res.info.iter), slack

    def _propagate(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States (K + 1, 6) of inputs (K, 3) from x0: x = Phi x0 + Gamma u, one product."""
        states: np.ndarray = (self._phi @ x0 + self._gamma @ u.ravel()).reshape(-1, 6)
        return states
