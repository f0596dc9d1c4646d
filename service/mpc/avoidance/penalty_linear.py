"""Linear penalty avoidance (Eq. 9, 11-14), an NLP solved with IPOPT.

Per tick and per (drone, obstacle) combination in reach, the term is switched on when the drone is
in danger (Eq. 9 as the text describes it; the printed inequality l > l_D is a typo):
    l(k) < l_D   and   l_sp(k) < l_M      (or already l(k) < l_M),
with l(k) the current clearance minus R_drone (Eq. 11) and l_sp the predicted closest approach
(Eq. 13): the distance from the obstacle to the drone's velocity ray p + v t, t >= 0 (velocity
relative to a moving obstacle), minus R_obs and R_drone — i.e. the perpendicular distance from the
obstacle to the velocity line when the obstacle is ahead, the current distance when it is behind.
For prisms the ray is sampled against the exact clearance. When on, the cost gets
sum_{s=1..K} -a (l(k+s|k) - l_M) (Eq. 12, 14), a = penalty_weight; pairs likewise with
l = ||p_i - p_j|| - 2 R_drone and the relative velocity. Soft: a plan may still collide.
"""

from __future__ import annotations

import numpy as np

from ..obstacles import Cylinder, Obstacle, clearance
from ..problem import Tick
from .nlp import NLPAvoidance, Selection

RAY_SAMPLES = 64


def closest_approach(obstacle: Obstacle, p: np.ndarray, v: np.ndarray, horizon_s: float) -> float:
    """Eq. 13: smallest clearance (m, surface) along the ray p + (v - v_obs) t, t >= 0."""
    rel = np.array(v[:2], dtype=float) - np.array(obstacle.velocity)
    speed2 = float(rel @ rel)
    if speed2 < 1e-12:
        return float(clearance(obstacle, p))
    if isinstance(obstacle, Cylinder):
        c = np.array(obstacle.center)
        t = max(0.0, float((c - p[:2]) @ rel) / speed2)
        return float(np.linalg.norm(p[:2] + rel * t - c)) - obstacle.radius
    reach = float(np.max(np.linalg.norm(np.array(obstacle.vertices) - p[:2], axis=1)))
    t_end = max(horizon_s, reach / np.sqrt(speed2))
    ts = np.linspace(0.0, t_end, RAY_SAMPLES)
    pts = np.repeat(p[None, :], RAY_SAMPLES, axis=0)
    pts[:, :2] += ts[:, None] * rel[None]
    return float(np.min(clearance(obstacle, pts)))


class LinearPenaltyAvoidance(NLPAvoidance):
    name = "penalty-linear"
    hard = False
    kind = "linear"

    def select(self, tick: Tick) -> Selection:
        prob = self.problem
        ap = prob.config.avoidance_params
        horizon_s = prob.config.horizon * prob.config.dt
        a = ap.penalty_weight
        combos = []
        for i, o in tick.obstacle_pairs:
            obstacle = tick.obstacles[o]
            p, v = tick.x0[i, :3], tick.x0[i, 3:]
            l_now = float(clearance(obstacle, p)) - ap.r_drone
            l_sp = closest_approach(obstacle, p, v, horizon_s) - ap.r_drone
            if l_now < ap.l_danger and (l_sp < ap.l_allowed or l_now < ap.l_allowed):
                combos.append((i, o))
        pairs = []
        for i, j in tick.pairs:
            d0 = tick.x0[j, :3] - tick.x0[i, :3]
            vr = tick.x0[j, 3:] - tick.x0[i, 3:]
            l_now = float(np.linalg.norm(d0)) - 2.0 * ap.r_drone
            speed2 = float(vr @ vr)
            t = 0.0 if speed2 < 1e-12 else max(0.0, -float(d0 @ vr) / speed2)
            l_sp = float(np.linalg.norm(d0 + vr * t)) - 2.0 * ap.r_drone
            if l_now < ap.l_danger and (l_sp < ap.l_allowed or l_now < ap.l_allowed):
                pairs.append((i, j))
        lbx, ubx = prob.layout.variable_bounds(prob.config.limits)
        return (sorted(combos), tuple(pairs), dict.fromkeys(combos, a), dict.fromkeys(pairs, a),
                lbx, ubx)
