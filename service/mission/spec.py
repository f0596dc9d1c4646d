"""Mission description (what the operator asks for), independent of the API models."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from service.errors import InvalidField

MissionType = Literal["waypoints", "case1", "case2"]
MissionEnd = Literal["hold", "land"]
MISSION_TYPES: tuple[str, ...] = ("waypoints", "case1", "case2")


class MissionSpecError(InvalidField):
    """A mission description is inconsistent (HTTP 422)."""


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Waypoint:
    position: Vec3          # fleet NED, m
    speed: float            # m/s of the leg ending at this waypoint


@dataclass(frozen=True)
class MissionSpec:
    type: MissionType
    altitude_m: float                          # formation altitude above the fleet origin, m
    waypoints: tuple[Waypoint, ...] = ()
    offsets: tuple[Vec3, ...] | None = None    # per vehicle (sorted system ids); None = ring
    spacing_m: float = 3.0                     # neighbour distance of the default ring formation
    end: MissionEnd = "hold"
    reengage: bool | None = None               # None: the service's ``reengage`` policy

    def __post_init__(self) -> None:
        if self.type not in MISSION_TYPES:
            raise MissionSpecError("type", f"{self.type!r} must be one of {MISSION_TYPES}")
        if not (math.isfinite(self.altitude_m) and self.altitude_m > 0):
            raise MissionSpecError("altitude_m", f"{self.altitude_m!r}: must be > 0")
        if self.type == "waypoints" and len(self.waypoints) < 2:
            raise MissionSpecError("waypoints", "a waypoints mission needs at least 2")
        for i, wp in enumerate(self.waypoints):
            if not (math.isfinite(wp.speed) and wp.speed > 0):
                raise MissionSpecError(f"waypoints.{i}.speed", f"{wp.speed!r}: must be > 0")
            if not all(math.isfinite(c) for c in wp.position):
                raise MissionSpecError(f"waypoints.{i}.position",
                                       f"{wp.position!r}: must be finite")
        if not (math.isfinite(self.spacing_m) and self.spacing_m > 0):
            raise MissionSpecError("formation.spacing_m", f"{self.spacing_m!r}: must be > 0")
        if self.end not in ("hold", "land"):
            raise MissionSpecError("end", f"{self.end!r}: must be 'hold' or 'land'")
