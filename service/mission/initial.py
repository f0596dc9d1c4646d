"""The mission a scenario starts the service with (its path as a mission the API can show)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from service.mission.spec import MissionSpec, MissionType, Vec3, Waypoint
from service.reference import Reference, WaypointReference

PAPER_CASES: dict[str, MissionType] = {"case1": "case1", "case2": "case2"}   # scenario: mission
LOW_START_M = 1.0     # a scenario starting lower than this (NED z > -1 m) flies at the default


class ScenarioFormation(Protocol):
    @property
    def offsets(self) -> np.ndarray: ...


class ScenarioPath(Protocol):
    """What the mission reads of a scenario (service.scenario.Scenario): the mission package
    does not import the scenario loader and the simulation behind it."""

    @property
    def name(self) -> str: ...
    @property
    def reference(self) -> Reference: ...
    @property
    def formation(self) -> ScenarioFormation: ...


def initial_mission(scenario: ScenarioPath | None, altitude_m: float) -> MissionSpec | None:
    """The paper cases by name, a waypoint reference as its waypoints and its formation as the
    mission's offsets (swarm64 is flown as its 8 x 8 grid, not as the 64-vehicle ring a
    mission without offsets would give: 61 m across, through a field 28 m wide); else None (no
    mission until one is PUT). ``altitude_m``: the service default, used when the scenario
    starts low."""
    if scenario is None:
        return None
    p0 = scenario.reference.sample(np.array([0.0]))[0][0]
    altitude = max(-float(p0[2]), 1.0) if p0[2] < -LOW_START_M else altitude_m
    case = PAPER_CASES.get(scenario.name)
    if case is not None:
        return MissionSpec(type=case, altitude_m=altitude)
    ref = scenario.reference
    if isinstance(ref, WaypointReference) and len(ref.waypoints) >= 2:
        wps = tuple(Waypoint(_vec3(w), float(s))
                    for w, s in zip(ref.waypoints[1:], ref.speeds, strict=True))
        offsets = np.asarray(scenario.formation.offsets, float)
        return MissionSpec(type="waypoints", altitude_m=altitude,
                           waypoints=(Waypoint(_vec3(ref.waypoints[0]), float(ref.speeds[0])),
                                      *wps),
                           offsets=tuple(_vec3(o) for o in offsets) if len(offsets) else None)
    return None


def _vec3(p: np.ndarray) -> Vec3:
    return float(p[0]), float(p[1]), float(p[2])
