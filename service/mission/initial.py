"""The mission a scenario starts the service with (its path as a mission the API can show)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from service.mission.spec import MissionSpec, Waypoint
from service.reference import WaypointReference

if TYPE_CHECKING:
    from service.scenario import Scenario

PAPER_CASES = ("case1", "case2")
LOW_START_M = 1.0     # a scenario starting lower than this (NED z > -1 m) flies at the default


def initial_mission(scenario: Scenario | None, altitude_m: float) -> MissionSpec | None:
    """The paper cases by name, a waypoint reference as its waypoints; else None (no mission
    until one is PUT). ``altitude_m``: the service default, used when the scenario starts low."""
    if scenario is None:
        return None
    p0 = scenario.reference.sample(np.array([0.0]))[0][0]
    altitude = max(-float(p0[2]), 1.0) if p0[2] < -LOW_START_M else altitude_m
    if scenario.name in PAPER_CASES:
        return MissionSpec(type=scenario.name, altitude_m=altitude)
    ref = scenario.reference
    if isinstance(ref, WaypointReference) and len(ref.waypoints) >= 2:
        wps = tuple(Waypoint(tuple(map(float, w)), float(s))
                    for w, s in zip(ref.waypoints[1:], ref.speeds, strict=True))
        return MissionSpec(type="waypoints", altitude_m=altitude,
                           waypoints=(Waypoint(tuple(map(float, ref.waypoints[0])),
                                               float(ref.speeds[0])), *wps))
    return None
