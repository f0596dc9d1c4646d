"""What the loop carries from one tick to the next for the solve: the plan flown and its age,
the inputs flown, the recovery's cuts, and a late solve still to be adopted."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.control.decision import Decision
from service.control.solver import Obstacle, SolveOutcome
from service.mpc import MPCResult, shifted_plan


@dataclass
class PlanMemory:
    plan: MPCResult | None = None
    age: int = 0                       # shifts of ``plan`` since it was solved
    ids: tuple[int, ...] = ()          # the vehicle set ``plan`` is for
    failures: int = 0                  # consecutive failed solves
    u_prev: dict[int, np.ndarray] = field(default_factory=dict)   # last input flown, by vehicle
    cuts: dict[str, Obstacle] = field(default_factory=dict)       # recovery's cuts, by id
    late_tick: tuple[int, tuple[int, ...]] | None = None   # tick and vehicles of a late solve

    def forget(self) -> None:
        self.plan = None
        self.age = 0
        self.ids = ()
        self.failures = 0

    def for_vehicles(self, sysids: tuple[int, ...]) -> None:
        if sysids != self.ids:
            self.forget()   # a plan for another vehicle set cannot be shifted onto this one

    def inputs_before(self, sysids: tuple[int, ...]) -> np.ndarray:
        return np.array([self.u_prev.get(s, np.zeros(3)) for s in sysids], float).reshape(-1, 3)

    def adopt_late(self, late: SolveOutcome | None, tick: int, sysids: tuple[int, ...]) -> bool:
        """A solve that missed its deadline but has landed since: its plan, advanced to now,
        is fresher than shifting an older one further. True when ``late`` was one to count."""
        if late is None or self.late_tick is None:
            return False
        solved_at, ids = self.late_tick
        self.late_tick = None
        result = late.result
        if result is None or not result.success or ids != sysids:
            return True
        age = tick - solved_at - 1
        if age + 1 >= result.u.shape[0]:
            return True
        plan: MPCResult | None = result
        for _ in range(age):
            plan = shifted_plan(plan) if plan is not None else None
        if plan is not None and np.all(np.isfinite(plan.u)) and np.all(np.isfinite(plan.x)):
            self.plan, self.age, self.ids = plan, age, sysids
        return True

    def remember(self, decision: Decision, sysids: tuple[int, ...]) -> None:
        self.plan = decision.plan
        self.age = decision.age
        self.ids = sysids if decision.plan is not None else ()
