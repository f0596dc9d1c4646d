"""Stage 1 of the tick: one snapshot of the fleet, read once, and the vehicles a solve flies.

Pure functions of the bridge's snapshot and the demand, so the stage is testable without a
loop: which vehicles are usable, which have gone stale (a position older than
``STALE_AFTER_S`` of simulated time: planned around, not with), and each fix's age.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from service.control.demand import ControlDemand, Vec3, VehicleView

STALE_AFTER_S = 0.5     # vehicle (simulated) s without a position update: planned around,
                        # not with (at --time-scale X that is 0.5 / X wall s)


@dataclass(frozen=True)
class Snapshot:
    """The fleet as this tick sees it, read once."""

    t: float                              # service time (simulated s)
    mono: float                           # bridge clock (time.monotonic) when it was read
    time_scale: float
    states: Mapping[int, VehicleView]

    def wall_age(self, sysid: int) -> float:
        """Wall seconds since the vehicle's last position update (0 when never stamped)."""
        last = getattr(self.states[sysid], "last_position_time", None)
        return 0.0 if last is None else self.mono - last

    def positions(self) -> np.ndarray:
        """(M, 3) positions of every vehicle that has one (the obstacle index's query)."""
        xyz = [st.position for st in self.states.values()
               if st is not None and getattr(st, "position", None) is not None]
        return np.array(xyz, float).reshape(-1, 3)

    def states_of(self, sysids: tuple[int, ...]) -> np.ndarray:
        """(N, 6) measured positions and velocities (of usable vehicles: both known)."""
        return np.array([[*xyz(self.states[s].position), *xyz(self.states[s].velocity)]
                         for s in sysids], float).reshape(-1, 6)

    def fix_ages(self, sysids: tuple[int, ...]) -> list[float]:
        """Simulated seconds since each fix was sampled (its autopilot time stamp on the bridge
        clock; until the clock offset is known, at least the time since it arrived)."""
        ages = []
        for s in sysids:
            age = getattr(self.states[s], "fix_age_s", None)
            if age is None:
                age = self.wall_age(s) * self.time_scale
            ages.append(max(0.0, float(age)))
        return ages


def xyz(p: Sequence[float] | None) -> Vec3:
    """A known position or velocity as three floats."""
    if p is None:
        raise ValueError("no position or velocity known")
    return (float(p[0]), float(p[1]), float(p[2]))


def finite3(p: object) -> Vec3 | None:
    """``p`` as three finite floats, or None."""
    try:
        out = xyz(p)  # type: ignore[arg-type]  # anything indexable; the except sorts it out
    except (TypeError, ValueError, IndexError, KeyError):
        return None
    return out if all(math.isfinite(v) for v in out) else None


def vehicle_usable(state: VehicleView | None) -> bool:
    return (state is not None and not state.lost and state.position is not None
            and state.velocity is not None)


@dataclass(frozen=True)
class Selection:
    """The plan's vehicles this tick: ``candidates`` usable and controlled, ``sysids`` those
    fresh enough to solve for; the others of ``candidates`` have gone stale."""

    candidates: tuple[int, ...]
    sysids: tuple[int, ...]

    @property
    def stale(self) -> tuple[int, ...]:
        return tuple(s for s in self.candidates if s not in self.sysids)


def usable_vehicles(demand: ControlDemand, states: Mapping[int, VehicleView]) -> tuple[int, ...]:
    """The plan's vehicles the demand flies that report a usable state."""
    plan = demand.plan
    return tuple(s for s in (plan.sysids if plan else ()) if vehicle_usable(states.get(s))
                 and (demand.controlled is None or s in demand.controlled))


def select(demand: ControlDemand, snap: Snapshot, stale_after_s: float = STALE_AFTER_S
           ) -> Selection:
    candidates = usable_vehicles(demand, snap.states)
    fresh = tuple(s for s in candidates
                  if snap.wall_age(s) * snap.time_scale <= stale_after_s)
    return Selection(candidates, fresh)
