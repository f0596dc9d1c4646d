"""What the mission asks of the control loop, tick by tick: the flight plan to track and which
vehicles to fly, hold or watch.

Control owns these types and the mission builds them, so the mission imports control and
control never imports the mission (no import circle between the two).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from service.control.obstacles import ObstacleRecord
from service.reference import Reference

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class FlightPlan:
    """One phase of flight: a reference for the formation point and offsets per vehicle."""

    reference: Reference
    sysids: tuple[int, ...]
    offsets: np.ndarray                   # (N, 3), row i for sysids[i]
    waypoints: np.ndarray                 # (M, 3) for display
    obstacle_shift: tuple[float, float]   # applied to scenario obstacles
    goal: np.ndarray                      # (3,) reference end point
    #: The offsets are fleet-frame and the formation is flown level and unturned (take-off:
    #: Eq. 3 would pitch a ground layout on its edge while the reference climbs straight up).
    level: bool = False

    @property
    def duration(self) -> float:
        return float(self.reference.duration)

    def path(self, points: int = 200) -> np.ndarray:
        t = np.linspace(0.0, max(self.duration, 1e-6), points)
        return self.reference.sample(t)[0]

    def offsets_for(self, sysids: tuple[int, ...]) -> np.ndarray:
        index = {s: i for i, s in enumerate(self.sysids)}
        return self.offsets[[index[s] for s in sysids]]


class VehicleView(Protocol):
    """What the loop reads of one vehicle's state (mavlink_bridge.VehicleState, a replayed
    one); the timing fields (``last_position_time``, ``fix_age_s``, ``latency_s``,
    ``uplink_latency_s``, ``autopilot``) are read when present."""

    @property
    def sysid(self) -> int: ...
    @property
    def position(self) -> Sequence[float] | None: ...
    @property
    def velocity(self) -> Sequence[float] | None: ...
    @property
    def lost(self) -> bool: ...


def uplink_latency_s(state: object) -> float | None:
    """The setpoints' way to the vehicle (s): TIMESYNC's uplink estimate, else the measured
    latency (a symmetric link), else None. One rule for the prediction and the identification,
    which must add and take off the same delay."""
    uplink = getattr(state, "uplink_latency_s", None)
    if uplink is None:
        uplink = getattr(state, "latency_s", None)
    return None if uplink is None else float(uplink)


class Fleet(Protocol):
    """What the loop needs of the bridge (or of a replay's)."""

    def snapshot(self) -> Mapping[int, VehicleView]: ...
    def send_acceleration(self, sysid: int, accel_ned: Vec3) -> None: ...
    def send_position_hold(self, sysid: int, position_common_ned: Vec3) -> None: ...


@dataclass(frozen=True)
class ControlDemand:
    """What the mission wants from this tick."""

    plan: FlightPlan | None = None
    t_ref: float = 0.0                         # reference time for step 0
    send: frozenset[int] = frozenset()         # vehicles whose accelerations go out
    hold: Mapping[int, Vec3] = field(default_factory=dict)   # position keep-alive setpoints
    # Mission vehicles the controller flies now (None: every usable one of the plan); the
    # others of the plan are planned around, not with.
    controlled: frozenset[int] | None = None
    obstacles: tuple[ObstacleRecord, ...] = ()   # vehicles not under our control, moving
    watch: tuple[int, ...] = ()     # also scored for separation (foreign vehicles; all of the
                                    # mission while the autopilots land and nothing is solved)
    v_max: float | None = None      # a tighter speed limit for this phase (join, landing)
    # Position uncertainty (m) of a vehicle beyond its fix's age, e.g. one re-joining after its
    # link came back: the separation of its pairs grows by it (the solve's pair_grow).
    uncertainty: Mapping[int, float] = field(default_factory=dict)


IDLE = ControlDemand()
