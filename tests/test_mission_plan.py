"""service.mission.plan: where a mission is placed, formation slots, takeoff and hold plans."""

import math

import numpy as np
import pytest

from service.mission.plan import (
    build_hold_plan,
    build_mission_plan,
    build_takeoff_plan,
    merged_waypoints,
    ring_offsets,
)
from service.mission.spec import MissionSpec, MissionSpecError, Waypoint
from service.reference import WaypointReference

NORTH = (Waypoint((2, 7.5, -5), 1.0), Waypoint((30, 7.5, -5), 1.0))
LINE = np.array([[0, 0, 0], [0, 5, 0], [0, 10, 0], [0, 15, 0]], float)   # stub homes, on ground


def test_ring_of_four_is_the_papers_square_at_45_degrees():
    off = ring_offsets(4, 3.0)
    np.testing.assert_allclose(np.linalg.norm(off, axis=1), 3.0 / math.sqrt(2))
    angles = np.degrees(np.arctan2(off[:, 1], off[:, 0])) % 360
    np.testing.assert_allclose(sorted(angles), [45, 135, 225, 315])
    d = np.linalg.norm(np.diff(np.vstack([off, off[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(d, 3.0)                 # neighbours spacing_m apart


def test_waypoint_mission_starts_above_the_centroid():
    legs = (Waypoint((20, 7.5, -5), 2.0), Waypoint((20, 20, -5), 1.0))
    spec = MissionSpec("waypoints", 5.0, legs)
    plan = build_mission_plan(spec, (1, 2, 3, 4), LINE, lambda name: None)
    np.testing.assert_allclose(plan.waypoints[0], [0, 7.5, -5])
    np.testing.assert_allclose(plan.goal, [20, 20, -5])
    np.testing.assert_allclose(plan.reference.sample(np.array([0.0]))[0][0], [0, 7.5, -5])


def test_a_first_waypoint_next_to_the_centroid_is_the_start_not_a_centimetre_leg():
    """The stubs' homes are 5.0095 m apart (geodesy), so a first waypoint at (0, 7.5) was
    1.4 cm from the centroid: that leg's blends were cut to 9 ms and the reference jumped from
    rest to 1.5 m/s in one tick."""
    homes = LINE * 1.0019
    legs = (Waypoint((0, 7.5, -10), 1.5), Waypoint((-18, 7.5, -10), 1.5),
            Waypoint((-18.2, 7.5, -10), 1.0))
    plan = build_mission_plan(MissionSpec("waypoints", 10.0, legs), (1, 2, 3, 4), homes,
                              lambda name: None)
    np.testing.assert_allclose(plan.waypoints, [[0, 7.5, -10], [-18.2, 7.5, -10]])
    t = np.arange(0.0, plan.duration, 0.01)
    _, vel = plan.reference.sample(t)
    accel = np.abs(np.diff(vel, axis=0)) / 0.01
    assert accel.max() <= 1.0 + 1e-6                  # the corner accel, from rest to 1.5 m/s
    assert merged_waypoints(np.zeros((1, 3)), np.zeros(0))[0].shape == (1, 3)


def test_default_slots_do_not_cross_the_line():
    spec = MissionSpec("waypoints", 5.0, NORTH)
    plan = build_mission_plan(spec, (1, 2, 3, 4), LINE, lambda name: None)
    # Flying north, vehicles west of the centroid (1, 2) take the west slots (y < 0).
    assert plan.offsets[0, 1] < 0 and plan.offsets[1, 1] < 0
    assert plan.offsets[2, 1] > 0 and plan.offsets[3, 1] > 0


def test_explicit_offsets_are_kept_in_order():
    offsets = tuple((0.0, 5.0 * i - 7.5, 0.0) for i in range(4))
    spec = MissionSpec("waypoints", 5.0, NORTH, offsets=offsets[::-1])
    plan = build_mission_plan(spec, (1, 2, 3, 4), LINE, lambda name: None)
    np.testing.assert_allclose(plan.offsets, np.array(offsets[::-1]))
    short = MissionSpec("waypoints", 5.0, spec.waypoints, offsets=offsets[:2])
    with pytest.raises(MissionSpecError) as info:
        build_mission_plan(short, (1, 2, 3, 4), LINE, lambda name: None)
    assert info.value.field == "formation.offsets"


def test_paper_case_is_shifted_to_the_fleet():
    base = WaypointReference(np.array([[0, 0, -10], [30, 0, -10], [30, 0, -22]], float), 1.5)
    offsets = ring_offsets(4, 2.0)
    plan = build_mission_plan(MissionSpec("case2", 6.0), (1, 2, 3, 4), LINE + np.array([100, 0, 0]),
                              lambda name: (base, offsets))
    np.testing.assert_allclose(plan.reference.sample(np.array([0.0]))[0][0], [100, 7.5, -6])
    np.testing.assert_allclose(plan.goal, [130, 7.5, -18])      # shape kept: 30 m, then 12 m up
    assert plan.obstacle_shift == (100.0, 7.5)
    assert plan.duration == pytest.approx(base.duration)


def test_takeoff_climbs_the_layout_and_hold_is_static():
    plan = build_takeoff_plan((1, 2, 3, 4), LINE, 5.0, 1.0)
    np.testing.assert_allclose(plan.offsets[:, 1], [-7.5, -2.5, 2.5, 7.5])
    end = plan.reference.sample(np.array([plan.duration + 1.0]))
    np.testing.assert_allclose(end[0][0], [0, 7.5, -5]) and np.testing.assert_allclose(end[1][0], 0)
    hold = build_hold_plan(plan, np.array([1.0, 2.0, -5.0]))
    p, v = hold.reference.sample(np.array([0.0, 10.0]))
    np.testing.assert_allclose(p, [[1, 2, -5]] * 2) and np.testing.assert_allclose(v, 0)
    np.testing.assert_allclose(hold.offsets, plan.offsets)


def test_spec_errors_name_fields():
    with pytest.raises(MissionSpecError) as info:
        MissionSpec("waypoints", 5.0, (Waypoint((0, 0, -5), -1.0), Waypoint((1, 0, -5), 1.0)))
    assert info.value.field == "waypoints.0.speed"
    with pytest.raises(MissionSpecError) as info:
        MissionSpec("case1", 0.0)
    assert info.value.field == "altitude_m"
