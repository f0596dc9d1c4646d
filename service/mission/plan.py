"""From a mission description and where the fleet is to a flight plan the controller flies.

Conventions (documented in docs/service.md):

* ``waypoints`` missions: the reference starts above the fleet's horizontal centroid at the
  formation altitude, then visits the given waypoints (fleet NED, absolute) at the given speeds;
  a waypoint within ``MIN_LEG_M`` of the point before replaces it (a first one next to the
  centroid: the mission starts there).
* ``case1`` / ``case2``: the paper's references (from the shipped scenario of that name) translated
  so that their start lies above the fleet's centroid at the formation altitude. The scenario's
  obstacles are moved by the same horizontal shift (they stay where the paper put them relative
  to the path).
* Formation: explicit per-vehicle offsets (kept as given, row i for the i-th smallest system
  id), else the scenario's offsets when the fleet size matches, else a ring of N vehicles whose
  neighbours are ``spacing_m`` apart, starting at 45 deg (four vehicles: the paper's square at
  45 deg about the reference point). Non-explicit slots are assigned to the vehicles by least
  total squared distance from where they are, so nobody crosses the fleet to reach its slot.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from service.control.demand import FlightPlan
from service.heading import first_rotation
from service.mission.spec import MissionSpec, MissionSpecError
from service.reference import Reference, WaypointReference

# A take-off shorter than this (m) is flown as a hold at the altitude (a two-point climb of no
# length has no speed profile); otherwise the climb's reference speeds up and slows down at
# CLIMB_ACCEL_MPS2 (m/s^2), well inside every scenario's a_max so the fleet climbs together.
CLIMB_MIN_M = 0.05
CLIMB_ACCEL_MPS2 = 1.0
# Waypoints closer than this (m) to the point before are the same point for a formation spaced
# metres apart: the later one replaces the earlier. A first waypoint next to the fleet's
# centroid made a first leg of centimetres, whose blends the reference must shorten to fit: the
# reference jumped from rest to leg speed in one tick (9 ms for 1.5 m/s, 160 m/s^2) and the
# vehicles trailed their slots by ~1 m for 2-3 s.
MIN_LEG_M = 0.5


class ShiftedReference:
    """A reference translated by a constant offset (velocity unchanged)."""

    def __init__(self, base: Reference, shift: np.ndarray) -> None:
        self.base = base
        self.shift = np.asarray(shift, dtype=float).reshape(3)
        self.duration = float(base.duration)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, vel = self.base.sample(t)
        return pos + self.shift, vel


def merged_waypoints(points: np.ndarray, speeds: np.ndarray,
                     min_leg_m: float = MIN_LEG_M) -> tuple[np.ndarray, np.ndarray]:
    """``points`` (M, 3) (the start, then the waypoints; ``speeds[i]`` for the leg to point
    i + 1) without legs shorter than ``min_leg_m``: a point that close to the one kept before
    replaces it (the operator's waypoint wins over the start above the centroid, the last over
    the one before), the leg to it keeps its speed."""
    kept = [np.asarray(points[0], float)]
    kept_speeds: list[float] = []
    for point, speed in zip(points[1:], speeds, strict=True):
        if float(np.linalg.norm(point - kept[-1])) > min_leg_m:
            kept.append(np.asarray(point, float))
            kept_speeds.append(float(speed))
        else:
            kept[-1] = np.asarray(point, float)
    return np.array(kept), np.array(kept_speeds)


def ring_offsets(n: int, spacing_m: float) -> np.ndarray:
    """N offsets on a horizontal circle, neighbours ``spacing_m`` apart, the first at 45 deg."""
    if n <= 1:
        return np.zeros((max(n, 0), 3))
    radius = spacing_m / (2.0 * math.sin(math.pi / n))
    angles = math.pi / 4 + 2.0 * math.pi * np.arange(n) / n
    return np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n)], axis=1)


ScenarioReferenceLoader = Callable[[str], tuple[Reference, np.ndarray | None]]


def _formation(spec: MissionSpec, n: int, scenario_offsets: np.ndarray | None) -> np.ndarray:
    if spec.offsets is not None:
        if len(spec.offsets) < n:
            raise MissionSpecError(
                "formation.offsets", f"{len(spec.offsets)} given for a fleet of {n} vehicles")
        return np.asarray(spec.offsets[:n], dtype=float)
    if scenario_offsets is not None and scenario_offsets.shape == (n, 3):
        return np.asarray(scenario_offsets, dtype=float)
    return ring_offsets(n, spec.spacing_m)


def build_mission_plan(spec: MissionSpec, sysids: tuple[int, ...], positions: np.ndarray,
                       load_reference: ScenarioReferenceLoader,
                       corner_accel: float = 1.0) -> FlightPlan:
    """Flight plan for the mission proper, starting above the fleet's centroid."""
    if not sysids:
        raise MissionSpecError("mission", "no vehicles to fly the mission with")
    centroid = np.asarray(positions, dtype=float).mean(axis=0)
    start = np.array([centroid[0], centroid[1], -spec.altitude_m])
    scenario_offsets: np.ndarray | None = None
    if spec.type == "waypoints":
        points, speeds = merged_waypoints(
            np.vstack([start] + [np.asarray(w.position, float) for w in spec.waypoints]),
            np.array([w.speed for w in spec.waypoints]))
        start = points[0]
        reference: Reference = (WaypointReference(points, speeds, accel=corner_accel)
                                if len(points) >= 2 else WaypointReference(points[:1]))
        waypoints = points
        shift = np.zeros(3)
    else:
        base, scenario_offsets = load_reference(spec.type)
        p0 = base.sample(np.array([0.0]))[0][0]
        shift = start - p0
        reference = ShiftedReference(base, shift)
        t = np.linspace(0.0, base.duration, 9)
        waypoints = reference.sample(t)[0]
    offsets = _formation(spec, len(sysids), scenario_offsets)
    if spec.offsets is None:
        offsets = assign_slots(offsets, np.asarray(positions, float), reference, start)
    goal = reference.sample(np.array([reference.duration]))[0][0]
    return FlightPlan(reference, tuple(sysids), offsets, waypoints,
                      (float(shift[0]), float(shift[1])), goal)


def _initial_rotation(reference: Reference) -> np.ndarray:
    """Eq. 3 rotation of the formation once the reference starts moving: the heading the
    flight starts on (service.heading), so the join leaves no turn for the start."""
    return first_rotation(reference)


def assign_slots(offsets: np.ndarray, positions: np.ndarray, reference: Reference,
                 start: np.ndarray) -> np.ndarray:
    """Permute the formation slots among the vehicles so that getting into formation from
    where they are is as short as possible (least total squared distance, horizontally): the
    default order would send the vehicles of a line across each other's paths."""
    if len(offsets) != len(positions) or len(offsets) < 2:
        return offsets
    slots = start + offsets @ _initial_rotation(reference).T
    diff = positions[:, None, :2] - slots[None, :, :2]
    rows, cols = linear_sum_assignment(np.einsum("ijk,ijk->ij", diff, diff))
    order = np.empty(len(offsets), dtype=int)
    order[rows] = cols
    return offsets[order]


def build_takeoff_plan(sysids: tuple[int, ...], positions: np.ndarray, altitude_m: float,
                       climb_speed: float) -> FlightPlan:
    """Vertical climb of the fleet as it stands: offsets are the current horizontal layout."""
    pos = np.asarray(positions, dtype=float)
    centroid = pos.mean(axis=0)
    offsets = pos - centroid
    offsets[:, 2] = 0.0
    top = np.array([centroid[0], centroid[1], -altitude_m])
    bottom = np.array([centroid[0], centroid[1], centroid[2]])
    if abs(top[2] - bottom[2]) < CLIMB_MIN_M:
        reference = WaypointReference(top[None, :])
    else:
        reference = WaypointReference(np.stack([bottom, top]), climb_speed,
                                      accel=CLIMB_ACCEL_MPS2)
    # Level: Eq. 3 would pitch the formation 90 degrees with the climb, flying the layout's
    # north offsets as altitude differences (half of them below the ground at the start).
    return FlightPlan(reference, tuple(sysids), offsets, np.stack([top]), (0.0, 0.0), top,
                      level=True)


def build_hold_plan(base: FlightPlan, point: np.ndarray) -> FlightPlan:
    """Hold the formation of ``base`` about a fixed point."""
    ref = WaypointReference(np.asarray(point, float)[None, :])
    return FlightPlan(ref, base.sysids, base.offsets, base.waypoints, base.obstacle_shift,
                      np.asarray(point, float), level=base.level)
