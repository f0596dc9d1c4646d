"""The interface every avoidance method implements (like one qpsolvers backend per solver)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar

from ..problem import MethodOutput, Problem, Tick


class AvoidanceMethod(ABC):
    """Solves Eq. 5 plus one method's avoidance terms for one tick.

    Built once per controller; a method keeps its solver objects between ticks and rebuilds them
    only when the structure (reserved obstacle / pair slots) must grow.
    """

    name: ClassVar[str]
    #: True when avoidance rows are hard constraints (a solved plan is collision-free up to the
    #: method's slack / tolerance); False for the penalty methods.
    hard: ClassVar[bool] = True

    def __init__(self, problem: Problem) -> None:
        self.problem = problem

    @abstractmethod
    def solve(self, tick: Tick) -> MethodOutput:
        """Solve one tick; never raises for a failed solve (ok=False with a status instead)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget solver warm-start state (duals)."""

    def forget_duals(self) -> None:
        """Forget the duals but keep the built solver (after a warm-up solve); defaults to
        :meth:`reset`."""
        self.reset()
