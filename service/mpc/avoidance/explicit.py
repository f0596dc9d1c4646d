"""Explicit non-convex avoidance constraints (Eq. 8), solved as an NLP with IPOPT.

For every drone i, obstacle o in reach and step s: sd(p_i(s), o(s)) >= R_drone + margin, with sd
the conservative smooth signed distance of nlp.py (exact for infinite cylinders: Eq. 8's
||p_i - c_o||_xy - R_o); for every pair in reach ||p_i(s) - p_j(s)||^2 >= (2 R_drone + margin)^2
(squared: smooth everywhere). Pairs and obstacles are limited to those that can come into contact
inside the trust region (selection.py).
"""

from __future__ import annotations

import casadi as ca

from ..config import AvoidanceParams
from ..problem import Tick
from .nlp import NLPAvoidance, Selection
from .registry import register
from .selection import PAIR_HYSTERESIS, close_pairs, select, trust_radii


@register
class ExplicitAvoidance(NLPAvoidance):
    name = "explicit"
    hard = True
    rows = True

    def obstacle_term(self, sd: ca.SX, weight: ca.SX, ap: AvoidanceParams) -> ca.SX:
        return sd - (ap.r_drone + ap.margin)

    def pair_term(self, dist2: ca.SX, weight: ca.SX, ap: AvoidanceParams,
                  separation: ca.SX) -> ca.SX:
        return dist2 - separation ** 2

    def select(self, tick: Tick) -> Selection:
        _, combos, pairs, lbx, ubx = select(self.problem, tick)
        return combos, pairs, {}, {}, lbx, ubx

    def reserve_pairs(self, tick: Tick) -> tuple[tuple[int, int], ...]:
        return close_pairs(self.problem, tick, trust_radii(self.problem), PAIR_HYSTERESIS)
