"""Linear penalty avoidance (Eq. 9, 11-14).

Per tick and per (drone, obstacle) combination in reach, the term is switched on when the drone is
in danger (Eq. 9 as the text describes it; the printed inequality l > l_D is a typo):
    l(k) < l_D   and   l_sp(k) < l_M      (or already l(k) < l_M),
with l(k) the current clearance minus R_drone (Eq. 11) and l_sp the predicted closest approach
(Eq. 13): the distance from the obstacle to the drone's velocity ray p + v t, t >= 0 (velocity
relative to a moving obstacle), minus R_obs and R_drone — i.e. the perpendicular distance from the
obstacle to the velocity line when the obstacle is ahead, the current distance when it is behind.
For prisms the ray is sampled against the exact clearance. Pairs likewise, with
l = ||p_i - p_j|| - 2 R_drone and the relative velocity, but over the prediction horizon only,
0 <= t <= K dt (the paper predicts the approach "over the prediction horizon"). Formation
neighbours are always within l_D of each other: along an unbounded ray, a relative drift of a
few cm/s that would close them in a minute switched their pair terms on, the push made the next
drift, and the formation never settled (forest, no time budget: drones 0.2-1.2 m off their slots
and moving at 0.1-0.7 m/s at the end, the goal not reached; now 0.002 m, at rest). Obstacles keep
the whole ray: an obstacle switches a term on only within l_D anyway, and cut at the horizon its
term comes on later and the swerve is sharper (paper Case 1: tracking error RMS 0.73 -> 1.19 m).

When on, the cost gets sum_{s=1..K} -a (l(k+s|k) - l_M) (Eq. 12, 14), a = penalty_weight. The
term is linear in l; l itself is linearised at the warm start (the shifted previous plan): around
the predicted position p_bar, l(p) = n^T p - h - R_drone with the separating plane (n, h) of
Eq. 15-16 through the obstacle's closest point (exact to first order: n is the gradient of the
clearance), and n_ij^T (p_j - p_i) - 2 R_drone for pairs. -a l then adds a constant linear cost, so
each tick is a convex QP (solved with OSQP, built once) that the next tick re-linearises. The
exact -a ||.|| term is concave, and IPOPT needed its full iteration budget on it with 16 drones;
the linearised one keeps the method's character (a constant push of a per step away from each
obstacle in danger) at QP speed.

The penalty alone is soft, and on the shipped scenarios it is not enough: with
``penalty_backstop = false`` (the paper's method as printed) crossing ends with 4 collisions and
forest with 76 (drones pushed into each other and into cylinders, a constant push of a per step
is no match for the tracking cost of a goal on the far side). By default
(AvoidanceParams.penalty_backstop) the QP therefore also keeps the polyhedral half-spaces of
Eq. 15-16 (clearance R_drone + margin, the same rows and selection as the polyhedral method) as
hard constraints: the penalty still shapes the path from l_allowed out, the half-spaces only bind
where the penalty has not kept the drone clear. To keep the penalty QP's speed, the QP without
rows is solved first and the backstop QP only when that plan comes within R_drone + margin of an
obstacle or a drone in reach (or the first solve failed). The QP without rows reserves none
(no pair rows, no obstacle slots, no slacks): the reserved pairs' rows, though inactive, and
their slacks (held at their bound by the slack weight) cost it up to 4x the ADMM iterations and
let it stop "solved" up to 0.8 m/s^2 from its optimum (docs/benchmarks.md, fourth pass). With
the backstop the method is hard (a plan inside R_drone is a failure, as for polyhedral); without
it it is soft and a plan may collide, which the result reports.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque

import numpy as np

from ..obstacles import Cylinder, Obstacle, clearance
from ..problem import MethodOutput, Problem, Tick
from ..separation import pair_growth, pair_separation
from .base import AvoidanceMethod
from .geometry import obstacle_halfspaces, pair_normals, predicted_clearance
from .registry import register

RAY_SAMPLES = 64
#: Share of the budget the QP without rows may use when the backstop is on.
FREE_SHARE = 0.4
#: After this many consecutive ticks whose penalty plan needed the backstop, the QP without rows
#: is skipped (the backstop QP gets the whole budget) while it is dear: its median wall time over
#: the last FREE_WINDOW solves at least FREE_SKIP_MIN_S. Forest (N = 16): the backstop was needed
#: on 409 of 450 ticks and the QP without rows took 17 ms of the 50 ms there, leaving the backstop
#: too little for its refactorisation (docs/benchmarks.md, fifth pass); case2's takes ~1 ms and is
#: never skipped. It is tried again every FREE_RETRY_EVERY-th tick.
FREE_SKIP_AFTER = 3
FREE_SKIP_MIN_S = 0.005
FREE_RETRY_EVERY = 5
FREE_WINDOW = 8


def closest_approach(obstacle: Obstacle, p: np.ndarray, v: np.ndarray,
                     horizon_s: float) -> np.ndarray:
    """Eq. 13 for drones at p (D, 3) with velocities v (D, 3): the smallest clearance (m, surface)
    of each along its ray p + (v - v_obs) t, t >= 0, (D,)."""
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    rel = np.asarray(v, dtype=float).reshape(-1, 3)[:, :2] - np.array(obstacle.velocity)
    speed2 = np.einsum("da,da->d", rel, rel)
    out = np.empty(len(p))
    still = speed2 < 1e-12
    if np.any(still):
        out[still] = clearance(obstacle, p[still])
    go = ~still
    if not np.any(go):
        return out
    pg, rg, s2 = p[go], rel[go], speed2[go]
    if isinstance(obstacle, Cylinder):
        c = np.array(obstacle.center)
        t = np.maximum(0.0, np.einsum("da,da->d", c - pg[:, :2], rg) / s2)
        out[go] = np.linalg.norm(pg[:, :2] + rg * t[:, None] - c, axis=1) - obstacle.radius
        return out
    verts = np.array(obstacle.vertices)
    reach = np.max(np.linalg.norm(verts[None] - pg[:, None, :2], axis=-1), axis=1)
    t_end = np.maximum(horizon_s, reach / np.sqrt(s2))
    ts = np.linspace(0.0, t_end, RAY_SAMPLES, axis=-1)  # (D, RAY_SAMPLES)
    pts = np.repeat(pg[:, None, :], RAY_SAMPLES, axis=1)
    pts[..., :2] += ts[..., None] * rg[:, None]
    out[go] = np.min(clearance(obstacle, pts), axis=1)
    return out


@register
class LinearPenaltyAvoidance(AvoidanceMethod):
    name = "penalty-linear"
    hard = False

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        from .polyhedral import PolyhedralAvoidance

        self.backstop = bool(problem.config.avoidance_params.penalty_backstop)
        # Instance attribute: hard only with the half-space backstop (module docstring).
        self.hard = self.backstop  # type: ignore[misc]
        # The tracking QP without avoidance rows (the penalty enters through q), and the same QP
        # with the polyhedral half-spaces, solved only when the first plan is not clear.
        self._qp = PolyhedralAvoidance(problem, reserve_pairs=False)
        self._guarded = PolyhedralAvoidance(problem) if self.backstop else None
        #: Consecutive ticks whose penalty plan needed the backstop, ticks since the QP without
        #: rows last ran, and its recent wall times (s).
        self._backstop_run = 0
        self._since_free = 0
        self._free_s: deque[float] = deque(maxlen=FREE_WINDOW)

    def _helpers(self) -> list[AvoidanceMethod]:
        return [m for m in (self._qp, self._guarded) if m is not None]

    def build_count(self) -> int:
        return sum(m.build_count() for m in self._helpers())

    def prepare(self, tick: Tick, obstacle_slots: int) -> float:
        free = dataclasses.replace(tick, obstacle_pairs=(), pairs=())
        spent = self._qp.prepare(free, 0)
        if self._guarded is not None:
            spent += self._guarded.prepare(tick, obstacle_slots)
        return spent

    def reset(self) -> None:
        self._backstop_run = self._since_free = 0
        for m in self._helpers():
            m.reset()

    def forget_duals(self) -> None:
        for m in self._helpers():
            m.forget_duals()

    def _clear(self, tick: Tick, u_blocks: np.ndarray) -> bool:
        """Does the plan keep R_drone + margin (the backstop's clearance) from every obstacle
        and drone that can come within reach, at every step?"""
        prob = self.problem
        lay = prob.layout
        ap = prob.config.avoidance_params
        if not np.all(np.isfinite(u_blocks)):
            return False
        pos = prob.plan_states(tick.x0, u_blocks)[1:, :, :3]
        times = prob.config.dt * np.arange(1, lay.k + 1)
        need = ap.r_drone + ap.margin
        for i, o in tick.obstacle_pairs:
            if np.min(predicted_clearance(tick.obstacles[o], pos[:, i], times)) < need:
                return False
        if tick.pairs:
            ij = np.array(tick.pairs).T
            d = np.linalg.norm(pos[:, ij[0]] - pos[:, ij[1]], axis=-1)
            if np.any(d < pair_separation(ap, tick.pair_grow, ij[0], ij[1])):
                return False
        return True

    def active(self, tick: Tick) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """The (drone, obstacle) combinations and pairs in danger now (Eq. 9, 11, 13), computed
        per obstacle and for all pairs at once (a Python loop per combination cost more than the
        QP on the forest)."""
        prob = self.problem
        ap = prob.config.avoidance_params
        horizon_s = prob.config.horizon * prob.config.dt
        danger: set[tuple[int, int]] = set()
        by_obstacle: dict[int, list[int]] = {}
        for i, o in tick.obstacle_pairs:
            by_obstacle.setdefault(o, []).append(i)
        for o, drones in by_obstacle.items():
            obstacle = tick.obstacles[o]
            p, v = tick.x0[drones, :3], tick.x0[drones, 3:]
            l_now = clearance(obstacle, p) - ap.r_drone
            l_sp = closest_approach(obstacle, p, v, horizon_s) - ap.r_drone
            hit = (l_now < ap.l_danger) & ((l_sp < ap.l_allowed) | (l_now < ap.l_allowed))
            danger.update((i, o) for i, h in zip(drones, hit, strict=True) if h)
        combos = [c for c in tick.obstacle_pairs if c in danger]
        pairs: list[tuple[int, int]] = []
        if tick.pairs:
            ij = np.array(tick.pairs)
            d0 = tick.x0[ij[:, 1], :3] - tick.x0[ij[:, 0], :3]
            vr = tick.x0[ij[:, 1], 3:] - tick.x0[ij[:, 0], 3:]
            # The pair's position uncertainty counts against it (service.mpc.separation).
            body = 2.0 * ap.r_drone + pair_growth(tick.pair_grow, ij[:, 0], ij[:, 1])
            l_now = np.linalg.norm(d0, axis=1) - body
            speed2 = np.einsum("pa,pa->p", vr, vr)
            moving = speed2 >= 1e-12
            t = np.zeros(len(ij))
            t[moving] = np.clip(-np.einsum("pa,pa->p", d0[moving], vr[moving])
                                / speed2[moving], 0.0, horizon_s)
            l_sp = np.linalg.norm(d0 + vr * t[:, None], axis=1) - body
            hit = (l_now < ap.l_danger) & ((l_sp < ap.l_allowed) | (l_now < ap.l_allowed))
            pairs = [p for p, h in zip(tick.pairs, hit, strict=True) if h]
        return combos, pairs

    def penalty_gradient(self, tick: Tick, combos: list[tuple[int, int]],
                         pairs: list[tuple[int, int]]) -> np.ndarray:
        """d/dz of sum_s -a l(k+s|k) with l linearised at the warm start, (nz,)."""
        prob = self.problem
        lay = prob.layout
        a = prob.config.avoidance_params.penalty_weight
        k = lay.k
        times = prob.config.dt * np.arange(1, k + 1)
        pos = lay.pos_idx()[1:]  # (K, N, 3)
        grad = np.zeros(lay.nz)
        guess = tick.guess_x[1:, :, :3]
        for i, o in combos:
            normals, _ = obstacle_halfspaces(tick.obstacles[o], guess[:, i], times)
            np.add.at(grad, pos[:, i].ravel(), -a * normals.ravel())
        for i, j in pairs:
            fb = np.tile(tick.x0[j, :3] - tick.x0[i, :3], (k, 1))
            n = pair_normals(guess[:, i], guess[:, j], fb)
            np.add.at(grad, pos[:, j].ravel(), -a * n.ravel())
            np.add.at(grad, pos[:, i].ravel(), a * n.ravel())
        return grad

    def skips_free(self, tick: Tick) -> bool:
        """Is the QP without rows skipped this tick (see FREE_SKIP_AFTER)? Never without a
        budget (there the outcome must not depend on the clock)."""
        return (self._guarded is not None and math.isfinite(tick.deadline)
                and self._backstop_run >= FREE_SKIP_AFTER
                and len(self._free_s) > 0
                and float(np.median(self._free_s)) >= FREE_SKIP_MIN_S
                and self._since_free + 1 < FREE_RETRY_EVERY)

    def solve(self, tick: Tick) -> MethodOutput:
        combos, pairs = self.active(tick)
        grad = self.penalty_gradient(tick, combos, pairs)
        if self.skips_free(tick):
            assert self._guarded is not None
            self._since_free += 1
            out = self._guarded.solve(dataclasses.replace(tick, q=tick.q + grad))
            out.status = (f"{out.status} (half-space backstop; penalty plan not solved: it "
                          f"needed the backstop on the last {self._backstop_run} ticks)")
            out.n_obstacle_terms = len(combos)
            out.n_pair_terms = len(pairs)
            return out
        self._since_free = 0
        free = dataclasses.replace(tick, q=tick.q + grad, obstacle_pairs=(), pairs=())
        if self._guarded is not None and math.isfinite(tick.deadline):
            # Leave the backstop QP its share of the budget.
            now = time.perf_counter()
            free = dataclasses.replace(free, deadline=now + FREE_SHARE * (tick.deadline - now))
        t_free = time.perf_counter()
        out = self._qp.solve(free)
        self._free_s.append(time.perf_counter() - t_free)
        needed = self._guarded is not None and (not out.ok or not self._clear(tick, out.u_blocks))
        self._backstop_run = self._backstop_run + 1 if needed else 0
        if needed:
            assert self._guarded is not None
            # The penalty did not keep the plan R_drone + margin clear: the backstop QP.
            backed = self._guarded.solve(dataclasses.replace(tick, q=tick.q + grad))
            backed.status = f"{backed.status} (half-space backstop; penalty plan: {out.status})"
            backed.iterations += out.iterations
            backed.build_time_s += out.build_time_s
            out = backed
        out.n_obstacle_terms = len(combos)
        out.n_pair_terms = len(pairs)
        return out
