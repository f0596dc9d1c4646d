"""Explicit non-convex avoidance constraints (Eq. 8), solved as an NLP with IPOPT.

For every drone i, obstacle o in reach and step s: sd(p_i(s), o(s)) >= R_drone + margin, with sd
the conservative smooth signed distance of nlp.py (exact for infinite cylinders: Eq. 8's
||p_i - c_o||_xy - R_o); for every pair in reach ||p_i(s) - p_j(s)||^2 >= (2 R_drone + margin)^2
(squared: smooth everywhere). Pairs and obstacles are limited to those that can come into contact
inside the trust region (selection.py).
"""

from __future__ import annotations

from ..problem import Tick
from .nlp import PAIR_HYSTERESIS, NLPAvoidance, Selection
from .selection import close_pairs, select, trust_radii


class ExplicitAvoidance(NLPAvoidance):
    name = "explicit"
    hard = True
    kind = "constraint"

    def select(self, tick: Tick) -> Selection:
        _, combos, pairs, lbx, ubx = select(self.problem, tick)
        return combos, pairs, {}, {}, lbx, ubx

    def reserve_pairs(self, tick: Tick) -> tuple[tuple[int, int], ...]:
        return close_pairs(self.problem, tick, trust_radii(self.problem), PAIR_HYSTERESIS)
