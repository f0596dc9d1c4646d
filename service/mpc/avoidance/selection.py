"""Trust region and the (drone, obstacle) / pair selection it allows (shared by the methods).

Positions may move at most rho_s per axis from the linearisation point (the warm start) at step
s, rho_s = min(a_max t_s^2, trust_region). Any two plans from x0 with inputs in the box differ by
at most a_max t_s^2 per axis at t_s = s dt, so the first part restricts nothing; the cap
(AvoidanceParams.trust_region, the classic SCP trust region) keeps linearisations honest and makes
the problems sparse: a pair needs terms only if its linearisation points come closer than
2 sqrt(3) rho_s + 2 R_drone + margin at some step, a (drone, obstacle) combination only if the
drone's clearance drops below sqrt(3) rho_s + R_drone + margin. Every other pair / obstacle is out
of contact for every plan inside the trust region. The trust region moves with the warm start each
tick, so the late part of the plan can change by up to trust_region per axis per tick (more for a
drone whose warm start needs a larger correction near an obstacle, see select). It is
imposed only on drones that actually have an omitted partner (a pair or obstacle reachable from x0
per reach.py but left out here); a drone with nothing left out flies unrestricted.
"""

from __future__ import annotations

import math

import numpy as np

from ..problem import Problem, Tick
from .geometry import linearised_halfspaces, predicted_clearance

ROOT3 = math.sqrt(3.0)
#: Extra distance (m) on the selection thresholds when a (re)build picks the reserved pair set,
#: so that pairs hovering around the threshold do not force rebuild after rebuild.
PAIR_HYSTERESIS = 0.25


def trust_radii(problem: Problem, extra: np.ndarray | None = None) -> np.ndarray:
    """rho_s per drone, (K, N): min(a_max t_s^2, trust_region + extra_i)."""
    cfg = problem.config
    n = problem.layout.n
    times = cfg.dt * np.arange(1, cfg.horizon + 1)
    cap = cfg.avoidance_params.trust_region + (np.zeros(n) if extra is None else extra)
    return np.asarray(np.minimum(cfg.limits.a_max * times[:, None] ** 2, cap[None, :]))


def confined_drones(tick: Tick, combos: list[tuple[int, int]],
                    pairs: tuple[tuple[int, int], ...]) -> np.ndarray:
    """(N,) bool: the drones with a reachable pair or obstacle left out of the problem (they get
    the trust box)."""
    confined = np.zeros(tick.x0.shape[0], dtype=bool)
    for i, j in set(tick.pairs) - set(pairs):
        confined[i] = confined[j] = True
    for i, _ in set(tick.obstacle_pairs) - set(combos):
        confined[i] = True
    return confined


def trust_bounds(problem: Problem, tick: Tick, rho: np.ndarray,
                 combos: list[tuple[int, int]],
                 pairs: tuple[tuple[int, int], ...]) -> tuple[np.ndarray, np.ndarray]:
    """Variable bounds of Eq. 5 with the position box intersected with the trust region for the
    drones that have an omitted pair or obstacle."""
    lay = problem.layout
    lo, hi = lay.variable_bounds(problem.config.limits, tick.origin)
    confined = confined_drones(tick, combos, pairs)
    if not np.any(confined):
        return lo, hi
    pos = lay.pos_idx()[1:, confined]
    centre = tick.guess_x[1:, confined, :3]
    box_lo, box_hi = lo[pos], hi[pos]
    r = rho[:, confined, None]
    lo[pos] = np.clip(centre - r, box_lo, box_hi)
    hi[pos] = np.clip(centre + r, box_lo, box_hi)
    return lo, hi


def pair_gaps(tick: Tick, rho: np.ndarray) -> np.ndarray:
    """Smallest possible centre distance of each reachable pair inside the trust regions."""
    if not tick.pairs:
        return np.zeros(0)
    ij = np.array(tick.pairs)
    c = tick.guess_x[1:, :, :3]
    d = np.linalg.norm(c[:, ij[:, 0]] - c[:, ij[:, 1]], axis=-1)  # (K, P)
    return np.asarray(np.min(d - ROOT3 * (rho[:, ij[:, 0]] + rho[:, ij[:, 1]]), axis=0))


def close_pairs(problem: Problem, tick: Tick, rho: np.ndarray,
                extra: float = 0.0) -> tuple[tuple[int, int], ...]:
    ap = problem.config.avoidance_params
    gaps = pair_gaps(tick, rho)
    need = 2.0 * ap.r_drone + ap.margin + extra
    return tuple(p for p, g in zip(tick.pairs, gaps, strict=True) if g < need)


def obstacle_gaps(problem: Problem, tick: Tick,
                  rho: np.ndarray) -> dict[tuple[int, int], float]:
    """Smallest guess clearance minus sqrt(3) rho_s of every reachable (drone, obstacle)."""
    k = rho.shape[0]
    times = problem.config.dt * np.arange(1, k + 1)
    out: dict[tuple[int, int], float] = {}
    by_obstacle: dict[int, list[int]] = {}
    for i, o in tick.obstacle_pairs:
        by_obstacle.setdefault(o, []).append(i)
    for o, drones in by_obstacle.items():
        pts = tick.guess_x[1:, drones, :3].transpose(1, 0, 2).reshape(-1, 3)
        cl = predicted_clearance(tick.obstacles[o], pts, np.tile(times, len(drones)))
        gap = np.min(cl.reshape(len(drones), k) - ROOT3 * rho[:, drones].T, axis=1)
        out.update({(i, o): float(g) for i, g in zip(drones, gap, strict=True)})
    return out


def close_obstacles(problem: Problem, tick: Tick, rho: np.ndarray) -> list[tuple[int, int]]:
    """(drone, obstacle index) combinations that can come within R_drone + margin."""
    ap = problem.config.avoidance_params
    gaps = obstacle_gaps(problem, tick, rho)
    return sorted(c for c, g in gaps.items() if g < ap.r_drone + ap.margin)


#: When a problem is (re)built and at most this many pairs are reachable (reach.py), all of them
#: get reserved rows (inactive until selected), so that small fleets never rebuild for a pair.
RESERVE_ALL_PAIRS = 8


def reserved_pairs(tick: Tick, *groups: tuple[tuple[int, int], ...]) -> tuple[tuple[int, int], ...]:
    """The pair set of a (re)build: the union of ``groups`` (the selected pairs, the reserve and
    the previously reserved ones: the set only grows), plus every reachable pair of a small
    fleet (at most RESERVE_ALL_PAIRS)."""
    out = set().union(*groups)
    if len(tick.pairs) <= RESERVE_ALL_PAIRS:
        out |= set(tick.pairs)
    return tuple(sorted(out))


#: Obstacle slots per drone reserved before flight (warm_up): the most (drone, obstacle)
#: combinations one drone needed at once on the shipped scenarios is 4 (forest); more in flight
#: means a rebuild on the control path (counted in AvoidanceMethod.builds).
WARM_UP_SLOTS = 4
#: Fleets up to this size get rows for every pair before flight (120 pairs at N = 16); larger
#: fleets reserve the pairs closer than WARM_UP_PAIR_RANGE at warm-up.
WARM_UP_ALL_PAIRS_MAX_N = 8
WARM_UP_PAIR_RANGE = 4.0


def warm_up_pairs(problem: Problem, tick: Tick) -> tuple[tuple[int, int], ...]:
    """The pair rows to reserve before flight: every pair of a fleet of up to
    WARM_UP_ALL_PAIRS_MAX_N drones (a crossing or a swap brings any two together), else those
    within WARM_UP_PAIR_RANGE of each other now (formation neighbours)."""
    n = problem.layout.n
    everyone = tuple((i, j) for i in range(n) for j in range(i + 1, n))
    if n <= WARM_UP_ALL_PAIRS_MAX_N:
        return everyone
    p = tick.x0[:, :3]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return tuple((i, j) for i, j in everyone if d[i, j] <= WARM_UP_PAIR_RANGE)


def grow_slots(current: int, need: int) -> int:
    """Reserved obstacle slots per drone: doubled until they fit ``need``."""
    slots = current
    while slots < need:
        slots = max(1, 2 * slots)
    return slots


def slot_assignment(combos: list[tuple[int, int]], n: int) -> dict[int, list[tuple[int, int]]]:
    """obstacle index -> [(drone, slot)] filling each drone's slots in order."""
    slot_of = np.zeros(n, dtype=int)
    out: dict[int, list[tuple[int, int]]] = {}
    for i, o in combos:
        out.setdefault(o, []).append((i, int(slot_of[i])))
        slot_of[i] += 1
    return out


def select(problem: Problem, tick: Tick) -> tuple[
        np.ndarray, list[tuple[int, int]], tuple[tuple[int, int], ...], np.ndarray, np.ndarray]:
    """(rho (K, N), obstacle combos, pairs, lbx, ubx) of the hard methods.

    A drone whose warm start comes closer than trust_region to an obstacle's inflated surface
    (or enters it, e.g. a newly sensed or a moving obstacle) may need a larger correction than one
    trust region: its trust region grows by that shortfall, and pairs and obstacles are selected
    with the grown region, so the exclusion argument still holds.
    """
    ap = problem.config.avoidance_params
    n = problem.layout.n
    rho = trust_radii(problem)
    combos = close_obstacles(problem, tick, rho)
    extra = np.zeros(n)
    need = np.zeros_like(rho)  # (K, N)
    if combos:
        k = rho.shape[0]
        times = problem.config.dt * np.arange(1, k + 1)
        inflated = ap.r_drone + ap.margin
        for i, o in combos:
            ob = tick.obstacles[o]
            pts = tick.guess_x[1:, i, :3]
            cl = predicted_clearance(ob, pts, times)
            short = inflated + ap.trust_region - float(np.min(cl))
            extra[i] = max(extra[i], short)
            nrm, off = linearised_halfspaces(ob, pts, times, tick.x0[i:i + 1], inflated)
            need[:, i] = np.maximum(need[:, i],
                                    off + inflated - np.einsum("sa,sa->s", nrm, pts))
        if np.any(extra > 0):
            rho = trust_radii(problem, np.maximum(extra, 0.0))
            combos = close_obstacles(problem, tick, rho)
    pairs = close_pairs(problem, tick, rho)
    # A row's half-space may ask for a larger move than the clearance says: where the warm start
    # is inside the inflated obstacle the normal is the drone's side of it (geometry.side_normal),
    # and a crossing obstacle pushes that plane along with it. A confined drone whose trust box
    # is narrower than that move makes the QP infeasible (the slack takes it, the plan is a
    # failure, and ADMM crawls for hundreds of iterations on that tick and the next: case2's
    # slowest ticks): at the steps where it is, its box grows to the move plus the margin (no
    # further than a_max t^2, which bounds every plan anyway), and the selection is made again
    # with it. Only confined drones: a larger radius elsewhere would only select more
    # (conservative) rows.
    confined = confined_drones(tick, combos, pairs)
    short_of = confined[None, :] & (need > rho)
    if np.any(short_of):
        cap = trust_radii(problem, np.full(n, math.inf))
        rho = np.where(short_of, np.minimum(cap, need + ap.margin), rho)
        combos = close_obstacles(problem, tick, rho)
        pairs = close_pairs(problem, tick, rho)
    lbx, ubx = trust_bounds(problem, tick, rho, combos, pairs)
    return rho, combos, pairs, lbx, ubx
