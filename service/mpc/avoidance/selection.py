"""Trust region and the (drone, obstacle) / pair selection it allows (shared by the methods).

Positions may move at most rho_s per axis from the linearisation point (the warm start) at step
s, rho_s = min(a_max t_s^2, trust_region). Any two plans from x0 with inputs in the box differ by
at most a_max t_s^2 per axis at t_s = s dt, so the first part restricts nothing; the cap
(AvoidanceParams.trust_region, the classic SCP trust region) keeps linearisations honest and makes
the problems sparse: a pair needs terms only if its linearisation points come closer than
2 sqrt(3) rho_s + 2 R_drone + margin at some step, a (drone, obstacle) combination only if the
drone's clearance drops below sqrt(3) rho_s + R_drone + margin. Every other pair / obstacle is out
of contact for every plan inside the trust region. The trust region moves with the warm start each
tick, so the late part of the plan can change by up to trust_region per axis per tick. It is
imposed only on drones that actually have an omitted partner (a pair or obstacle reachable from x0
per reach.py but left out here); a drone with nothing left out flies unrestricted.
"""

from __future__ import annotations

import math

import numpy as np

from ..problem import Problem, Tick
from .geometry import predicted_clearance

ROOT3 = math.sqrt(3.0)


def trust_radii(problem: Problem) -> np.ndarray:
    """rho_s for s = 1..K, (K,)."""
    cfg = problem.config
    times = cfg.dt * np.arange(1, cfg.horizon + 1)
    return np.minimum(cfg.limits.a_max * times**2, cfg.avoidance_params.trust_region)


def trust_bounds(problem: Problem, tick: Tick, rho: np.ndarray,
                 combos: list[tuple[int, int]],
                 pairs: tuple[tuple[int, int], ...]) -> tuple[np.ndarray, np.ndarray]:
    """Variable bounds of Eq. 5 with the position box intersected with the trust region for the
    drones that have an omitted pair or obstacle."""
    lay = problem.layout
    lo, hi = lay.variable_bounds(problem.config.limits)
    confined = np.zeros(lay.n, dtype=bool)
    for i, j in set(tick.pairs) - set(pairs):
        confined[i] = confined[j] = True
    for i, _ in set(tick.obstacle_pairs) - set(combos):
        confined[i] = True
    if not np.any(confined):
        return lo, hi
    pos = lay.pos_idx()[1:, confined]
    centre = tick.guess_x[1:, confined, :3]
    box_lo, box_hi = lo[pos], hi[pos]
    lo[pos] = np.clip(centre - rho[:, None, None], box_lo, box_hi)
    hi[pos] = np.clip(centre + rho[:, None, None], box_lo, box_hi)
    return lo, hi


def pair_gaps(tick: Tick, rho: np.ndarray) -> np.ndarray:
    """Smallest possible centre distance of each reachable pair inside the trust region."""
    if not tick.pairs:
        return np.zeros(0)
    ij = np.array(tick.pairs)
    c = tick.guess_x[1:, :, :3]
    d = np.linalg.norm(c[:, ij[:, 0]] - c[:, ij[:, 1]], axis=-1)  # (K, P)
    return np.min(d - 2.0 * ROOT3 * rho[:, None], axis=0)


def close_pairs(problem: Problem, tick: Tick, rho: np.ndarray,
                extra: float = 0.0) -> tuple[tuple[int, int], ...]:
    ap = problem.config.avoidance_params
    gaps = pair_gaps(tick, rho)
    need = 2.0 * ap.r_drone + ap.margin + extra
    return tuple(p for p, g in zip(tick.pairs, gaps, strict=True) if g < need)


def close_obstacles(problem: Problem, tick: Tick, rho: np.ndarray) -> list[tuple[int, int]]:
    """(drone, obstacle index) combinations that can come within R_drone + margin."""
    ap = problem.config.avoidance_params
    k = len(rho)
    times = problem.config.dt * np.arange(1, k + 1)
    out = []
    by_obstacle: dict[int, list[int]] = {}
    for i, o in tick.obstacle_pairs:
        by_obstacle.setdefault(o, []).append(i)
    for o, drones in by_obstacle.items():
        pts = tick.guess_x[1:, drones, :3].transpose(1, 0, 2).reshape(-1, 3)
        cl = predicted_clearance(tick.obstacles[o], pts, np.tile(times, len(drones)))
        gap = np.min(cl.reshape(len(drones), k) - ROOT3 * rho[None], axis=1)
        out += [(i, o) for i, g in zip(drones, gap, strict=True) if g < ap.r_drone + ap.margin]
    return sorted(out)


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
    """(rho, obstacle combos, pairs, lbx, ubx) of the hard methods.

    A drone whose warm start comes within trust_region of an obstacle's inflated surface
    (clearance < R_drone + margin + trust_region somewhere) is freed from the trust region: its
    correction may need more than one trust region, so all its pairs and obstacles reachable from
    x0 (reach.py) enter the problem instead, and nothing is left out for it.
    """
    ap = problem.config.avoidance_params
    rho = trust_radii(problem)
    combos = set(close_obstacles(problem, tick, rho))
    pairs = set(close_pairs(problem, tick, rho))
    k = len(rho)
    times = problem.config.dt * np.arange(1, k + 1)
    free: set[int] = set()
    for i, o in combos:
        cl = predicted_clearance(tick.obstacles[o], tick.guess_x[1:, i, :3], times)
        if float(np.min(cl)) < ap.r_drone + ap.margin + ap.trust_region:
            free.add(i)
    if free:
        combos |= {(i, o) for i, o in tick.obstacle_pairs if i in free}
        pairs |= {(i, j) for i, j in tick.pairs if i in free or j in free}
    combo_list = sorted(combos)
    pair_tuple = tuple(sorted(pairs))
    lbx, ubx = trust_bounds(problem, tick, rho, combo_list, pair_tuple)
    return rho, combo_list, pair_tuple, lbx, ubx
