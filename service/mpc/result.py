"""The MPC's answer for one tick."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MPCResult:
    """One solved (or failed) tick of the formation MPC.

    ``u`` (K, N, 3) are the planned inputs, held constant after the control horizon C; ``x``
    (K + 1, N, 6) the states predicted with the exact model, ``x[0]`` = x0. ``cost`` is the Eq. 17
    tracking value V(x_k) = sum_{s=0}^{K-1} (e_s^T Q e_s + u_s^T R u_s) + e_K^T P e_K of the
    returned plan (avoidance terms excluded, so that methods compare; for consensus the stage term
    is Eq. 7's). Both arrays are always finite, also when ``success`` is False (then they
    hold a fallback plan and ``status`` says which).

    ``solve_time_s`` is the wall time of the whole ``solve`` call (including any rebuild, whose
    share is ``build_time_s``). ``n_obstacle_terms`` counts (drone, obstacle) combinations in the
    problem, ``n_pair_terms`` drone pairs in it. ``slack`` is the largest exact-penalty slack of
    the hard avoidance rows (m);
    ``min_clearance_m`` / ``min_separation_m`` are the smallest surface clearance minus R_drone and
    centre distance minus 2 R_drone of the plan against the obstacles and pairs in the problem.
    """

    success: bool
    status: str
    method: str
    u: np.ndarray
    x: np.ndarray
    cost: float
    solve_time_s: float
    build_time_s: float
    iterations: int
    n_obstacle_terms: int
    n_pair_terms: int
    slack: float = 0.0
    min_clearance_m: float = math.inf
    min_separation_m: float = math.inf
    dt: float | None = None
    #: Ticks since this plan was solved (0 = solved now; a shifted fallback plan ages by one).
    age: int = 0
    #: The solver stopped at the time budget (or its iteration cap) before converging; with
    #: success True its last iterate passed the controller's checks and is the plan.
    truncated: bool = False
    #: Distributed controller: each vehicle's own solve time (N,) in s (None: one fleet solve).
    agent_solve_times_s: np.ndarray | None = None
    #: Distributed controller: vehicles whose solve failed and whose rows of ``u`` / ``x`` are
    #: their own braking fallback. The plan is still the one to fly (see :meth:`flyable`).
    braked: tuple[int, ...] = ()
    #: The per-vehicle (A, B) that predicted ``x`` (None: the double integrator of Eq. 1 with
    #: ``dt``), so that a shifted plan is re-predicted with the same model.
    model: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def horizon(self) -> int:
        return int(self.u.shape[0])

    @property
    def flyable(self) -> bool:
        """True when the plan may be applied: solved, or a distributed plan in which the failed
        vehicles already brake in their own corridors while the others fly their solutions."""
        return bool(self.success or self.braked)

    def first_input(self) -> np.ndarray:
        """The input to apply now, (N, 3)."""
        return np.array(self.u[0], dtype=float)
