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
    #: A checked plan whose clearance minus the drone radii (m) is at or below this touches an
    #: obstacle or drone (a failure for a hard method): solver tolerance allows a millimetre.
    contact_clearance_m: ClassVar[float] = -1e-3

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        #: Solver (re)constructions so far, warm-up included (the control path should see none).
        self.builds = 0

    @abstractmethod
    def solve(self, tick: Tick) -> MethodOutput:
        """Solve one tick; never raises for a failed solve (ok=False with a status instead)."""

    def prepare(self, tick: Tick, obstacle_slots: int) -> float:
        """Build the solver for the worst case before flight: ``obstacle_slots`` per drone and
        the pairs of selection.warm_up_pairs, so that no tick in flight pays a (re)build.
        Returns the seconds it took; the default has nothing to build."""
        return 0.0

    def build_count(self) -> int:
        """Solver constructions of this method and of any helper method it owns."""
        return self.builds

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget solver warm-start state (duals)."""

    def forget_duals(self) -> None:
        """Forget the duals but keep the built solver (after a warm-up solve); defaults to
        :meth:`reset`."""
        self.reset()
