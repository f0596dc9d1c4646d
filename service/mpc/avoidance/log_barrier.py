"""Log-barrier avoidance (Eq. 10): sum over the horizon of -a log(l) for sensed obstacles and pairs.

l is Eq. 11/12's clearance minus R_drone, minus the margin as well (sd of nlp.py - R_drone -
margin for obstacles, ||p_i - p_j|| - 2 R_drone - margin for pairs): the barrier acts at the
samples only, and the margin covers the motion between them as it does for the hard methods.
The barrier is never clipped or smoothed, so it is +inf at
contact and undefined inside: IPOPT backtracks on the resulting non-finite values, the initial
guess is made strictly feasible (when a newly sensed obstacle or a drone sits on the warm start,
the polyhedral QP of Eq. 15-16 supplies a plan with clearance >= R_drone + margin, else braking),
and a returned plan with any l <= 0 is reported as success=False. Terms are limited to obstacles
and pairs that can come into contact inside the trust region (selection.py); the others stay at
least R_drone + margin away anyway.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import casadi as ca
import numpy as np

from ..config import AvoidanceParams
from ..fallback import braking_plan
from ..problem import Problem, Tick
from .base import AvoidanceMethod
from .nlp import EPS, NLPAvoidance, Selection, min_l
from .registry import register
from .selection import PAIR_HYSTERESIS, close_pairs, select, trust_radii

#: Smallest l (m) an initial guess must keep to count as strictly feasible.
REPAIR_GAP = 1e-3
#: Extra clearance (m) the repair QP keeps so that its plan is strictly inside the barrier.
REPAIR_MARGIN = 0.15
#: Share of the time left that the repair QP may use.
REPAIR_SHARE = 0.3


@register
class LogBarrierAvoidance(NLPAvoidance):
    name = "log-barrier"
    hard = True
    rows = False
    #: Eq. 10's exact Hessian is indefinite near obstacles (-log of a convex distance), so
    #: IPOPT's inertia correction refactors whole iterations; L-BFGS is positive definite:
    #: forest p99 91-154 -> 55-95 ms and max 395-421 -> 96-144 ms under load (docs/benchmarks.md,
    #: "Sixth pass").
    hessian = "limited-memory"
    #: Eq. 10 is undefined at l <= 0, so any contact at all fails the plan.
    contact_clearance_m = 0.0

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        self._repair: AvoidanceMethod | None = None

    def build_count(self) -> int:
        return super().build_count() + (self._repair.build_count() if self._repair else 0)

    def prepare(self, tick: Tick, obstacle_slots: int) -> float:
        t0 = time.perf_counter()
        super().prepare(tick, obstacle_slots)
        self._repair_method().prepare(tick, obstacle_slots)
        return time.perf_counter() - t0

    def forget_duals(self) -> None:
        super().forget_duals()
        if self._repair is not None:
            self._repair.forget_duals()

    def select(self, tick: Tick) -> Selection:
        _, combos, pairs, lbx, ubx = select(self.problem, tick)
        a = self.problem.config.avoidance_params.barrier_weight
        return combos, pairs, dict.fromkeys(combos, a), dict.fromkeys(pairs, a), lbx, ubx

    def obstacle_term(self, sd: ca.SX, weight: ca.SX, ap: AvoidanceParams) -> ca.SX:
        return -weight * ca.log(sd - ap.r_drone - ap.margin)

    def pair_term(self, dist2: ca.SX, weight: ca.SX, ap: AvoidanceParams,
                  separation: ca.SX) -> ca.SX:
        return -weight * ca.log(ca.sqrt(dist2 + EPS) - separation)

    def check_plan(self, z: np.ndarray, tick: Tick, combos: list[tuple[int, int]],
                   pairs: tuple[tuple[int, int], ...], status: str) -> tuple[bool, str]:
        """A barrier plan with any l <= 0 (Eq. 10 undefined) is a failure, never clipped."""
        lay = self.problem.layout
        x = self.problem.plan_states(tick.x0, z[: lay.nu].reshape(lay.c, lay.n, 3))
        lmin = min_l(self.problem, tick, x, combos, pairs)
        if lmin <= 0.0:
            return False, f"{status}, barrier argument l = {lmin:.3g} <= 0"
        return True, status

    def reserve_pairs(self, tick: Tick) -> tuple[tuple[int, int], ...]:
        return close_pairs(self.problem, tick, trust_radii(self.problem), PAIR_HYSTERESIS)

    def prepare_guess(self, tick: Tick, u0: np.ndarray, combos: list[tuple[int, int]],
                      pairs: tuple[tuple[int, int], ...]) -> np.ndarray | None:
        """A strictly feasible initial guess: the warm start if every l > 0 along it, else the
        polyhedral QP's plan (hard clearance R_drone + margin, i.e. l >= 0 up to its slack), else
        braking; None when none is (Eq. 10 is undefined at the start: IPOPT would stop on
        Invalid_Number_Detected)."""
        lay = self.problem.layout
        candidates: list[Callable[[], np.ndarray | None]] = [
            lambda: u0, lambda: self._repair_qp(tick), lambda: self._braking(tick)]
        for make in candidates:
            guess = make()
            if guess is None or not np.all(np.isfinite(guess)):
                continue
            x = self.problem.plan_states(tick.x0, guess.reshape(lay.c, lay.n, 3))
            if min_l(self.problem, tick, x, combos, pairs) > REPAIR_GAP:
                return guess.ravel()
        return None

    def _repair_qp(self, tick: Tick) -> np.ndarray | None:
        if math.isfinite(tick.deadline):
            # A share of the budget only: IPOPT still has to run from this guess.
            now = time.perf_counter()
            tick = dataclasses.replace(tick, deadline=now + REPAIR_SHARE * (tick.deadline - now))
        out = self._repair_method().solve(tick)
        return out.u_blocks.ravel() if out.ok else None

    def _repair_method(self) -> AvoidanceMethod:
        if self._repair is None:
            from .polyhedral import PolyhedralAvoidance

            # The QP keeps R_drone + margin + REPAIR_MARGIN, so its plan has l >= REPAIR_MARGIN.
            cfg = self.problem.config
            ap = dataclasses.replace(cfg.avoidance_params,
                                     margin=cfg.avoidance_params.margin + REPAIR_MARGIN)
            problem = dataclasses.replace(
                self.problem, config=dataclasses.replace(cfg, avoidance_params=ap))
            self._repair = PolyhedralAvoidance(problem)
        return self._repair

    def _braking(self, tick: Tick) -> np.ndarray:
        cfg = self.problem.config
        u, _ = braking_plan(tick.x0, cfg.limits, cfg.dt, cfg.control_horizon)
        return u.ravel()
