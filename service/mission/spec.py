"""Mission description (what the operator asks for), independent of the API models."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from service import bounds as B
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
        # The same bounds as the API (service/bounds.py): a mission from a .plan file or a
        # scenario is held to them too, so nothing out of bounds is ever stored.
        if self.type not in MISSION_TYPES:
            raise MissionSpecError("type", f"{self.type!r} must be one of {MISSION_TYPES}")
        if not B.within(self.altitude_m, 1e-9, B.ALTITUDE_MAX_M):
            raise MissionSpecError("altitude_m", f"{self.altitude_m!r}: must be > 0 and <= "
                                   f"{B.ALTITUDE_MAX_M}")
        if self.type == "waypoints" and len(self.waypoints) < 2:
            raise MissionSpecError("waypoints", "a waypoints mission needs at least 2")
        if len(self.waypoints) > B.WAYPOINTS_MAX:
            raise MissionSpecError("waypoints", f"{len(self.waypoints)}: at most "
                                   f"{B.WAYPOINTS_MAX}")
        for i, wp in enumerate(self.waypoints):
            if not B.within(wp.speed, 1e-9, B.SPEED_MAX_MPS):
                raise MissionSpecError(f"waypoints.{i}.speed", f"{wp.speed!r}: must be > 0 and "
                                       f"<= {B.SPEED_MAX_MPS}")
            if not B.position_ok(wp.position):
                raise MissionSpecError(f"waypoints.{i}.position",
                                       f"{wp.position!r}: must be finite, within "
                                       f"{B.HORIZONTAL_M:.0f} m of the origin")
        if self.offsets is not None:
            if len(self.offsets) > B.VEHICLES_MAX:
                raise MissionSpecError("formation.offsets", f"at most {B.VEHICLES_MAX}")
            for i, off in enumerate(self.offsets):
                if len(off) != 3 or not all(B.within(c, -B.OFFSET_MAX_M, B.OFFSET_MAX_M)
                                            for c in off):
                    raise MissionSpecError(f"formation.offsets.{i}", f"{off!r}: three finite "
                                           f"numbers within {B.OFFSET_MAX_M:.0f} m")
        if not B.within(self.spacing_m, 1e-9, 100.0):
            raise MissionSpecError("formation.spacing_m", f"{self.spacing_m!r}: must be > 0 and "
                                   "<= 100")
        if self.end not in ("hold", "land"):
            raise MissionSpecError("end", f"{self.end!r}: must be 'hold' or 'land'")
