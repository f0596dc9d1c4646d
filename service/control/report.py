"""Stage 7 of the tick: what it reports -- the frame's TickReport, the safety scores and the
formation error (against the heading the core holds, Eq. 3)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from service.control.demand import ControlDemand, FlightPlan, VehicleView
from service.control.metrics import LoopMetrics
from service.control.obstacles import ObstacleRecord
from service.control.request import Setup
from service.control.snapshot import xyz
from service.control.solver import Obstacle, SolveKey
from service.mpc import desired_states
from service.mpc.formation import rotations_along
from service.reference import reference_window

CollisionSink = Callable[[str], None]


@dataclass(frozen=True)
class TickReport:
    tick: int
    t: float
    snapshot: Mapping[int, VehicleView]
    sysids: tuple[int, ...]                    # vehicles in the solve
    inputs: dict[int, list[float]]             # what was sent (or computed, in shadow mode)
    plans: dict[int, list[list[float]]]        # predicted positions over the horizon
    ref_position: list[float] | None
    ref_velocity: list[float] | None
    obstacles: list[ObstacleRecord]
    source: str | None                         # solve | shifted | brake | None (no solve)
    warnings: list[dict[str, object]]


def silent_positions(demand: ControlDemand, states: Mapping[int, VehicleView],
                     sysids: tuple[int, ...]) -> dict[int, tuple[float, float, float]]:
    """Vehicles of the plan (and those watched) left out of the solve, where they are."""
    plan_ids = demand.plan.sysids if demand.plan is not None else ()
    return {s: xyz(states[s].position) for s in (*plan_ids, *demand.watch)
            if s not in sysids and s in states and states[s].position is not None}


def score_safety(metrics: LoopMetrics, sysids: tuple[int, ...], positions: np.ndarray,
                 scored: Sequence[Obstacle], silent: dict[int, tuple[float, float, float]] | None,
                 on_collision: CollisionSink) -> list[dict[str, object]]:
    warnings = metrics.update_safety(sysids, positions, list(scored), silent)
    for what in metrics.new_collisions:
        on_collision(what)
    return warnings


def watched(demand: ControlDemand, states: Mapping[int, VehicleView]
            ) -> tuple[tuple[int, ...], np.ndarray]:
    """Vehicles nobody solves for (the autopilots are landing them), still scored for
    separation so a landing onto another vehicle is a collision in the metrics."""
    ids = tuple(s for s in demand.watch if s in states and states[s].position is not None)
    return ids, np.array([states[s].position for s in ids], float).reshape(-1, 3)


class FormationError:
    """The formation error of what was measured, against the reference when it was measured:
    the fixes are a link delay old, the planning window starts a lead ahead of now. The
    heading mirrors the core's hold (Eq. 3 is undefined at rest or climbing vertically),
    computed once per tick for the fix time and the window."""

    def __init__(self) -> None:
        self._hold: np.ndarray | None = None
        self._key: SolveKey | None = None
        #: Each solved vehicle's distance from its slot at the last update, m.
        self.slot_errors: dict[int, float] = {}

    def slot_error(self, sysid: int) -> float | None:
        """``sysid``'s distance from its slot at the last update (None: not in that solve)."""
        return self.slot_errors.get(sysid)

    def _mean(self, setup: Setup, positions: np.ndarray, desired: np.ndarray) -> float:
        errors = np.linalg.norm(positions - desired, axis=1)
        self.slot_errors = dict(zip(setup.sysids, errors.tolist(), strict=True))
        return float(errors.mean())

    def update(self, setup: Setup, plan: FlightPlan, t_ref: float, ref_vel: np.ndarray,
               ages: list[float], positions: np.ndarray) -> float:
        if setup.key != self._key:
            self._hold, self._key = None, setup.key
        cfg = setup.config
        t_fix = t_ref - float(np.mean(ages))
        fix_pos, fix_vel = reference_window(plan.reference, t_fix, cfg.dt, 0)
        if setup.heading is not None:
            # The heading the core flies (turn-limited), at the fix time; the next hold
            # mirrors the core's after a window of these.
            rot = setup.heading.rotations(np.array([t_fix, t_ref + cfg.dt]))
            desired = desired_states(setup.formation, fix_pos, fix_vel, rotations=rot[:1])
            self._hold = rot[1]
            return self._mean(setup, positions, desired[0, :, :3])
        # One heading computation: the fix time first, then the window (whose step 1 is the
        # heading the core holds next).
        rots = rotations_along(np.vstack([fix_vel, ref_vel]), self._hold)
        desired = desired_states(setup.formation, fix_pos, fix_vel, rotations=rots[:1])[0, :, :3]
        self._hold = rots[min(2, len(rots) - 1)]
        return self._mean(setup, positions, desired)

