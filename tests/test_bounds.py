"""The bounds table (service/bounds.py) is enforced where things are stored, not only at the API:
the obstacle store and the mission description refuse what the control loop could not fly."""

from __future__ import annotations

import math

import pytest

from service import bounds as B
from service.control.obstacles import ObstacleInvalid, ObstacleRecord, ObstacleStore
from service.mission.spec import MissionSpec, MissionSpecError, Waypoint


def cylinder(**kw: object) -> ObstacleRecord:
    fields: dict = {"id": "", "kind": "cylinder", "center": (700.0, 700.0), "radius": 1.0}
    fields.update(kw)
    return ObstacleRecord(**fields)


@pytest.mark.parametrize(("changes", "field"), [
    ({"velocity": (1e308, 0.0)}, "velocity"),          # reached inf 2 s later and ended the loop
    ({"velocity": (math.nan, 0.0)}, "velocity"),
    ({"velocity": (80.0, 80.0)}, "velocity"),
    ({"radius": 1e308}, "radius"),
    ({"radius": math.inf}, "radius"),
    ({"center": (math.inf, 0.0)}, "center"),
    ({"center": (2e5, 0.0)}, "center"),
    ({"z_min": -math.inf}, "z_min"),
    ({"kind": "prism", "center": None, "radius": None,
      "vertices": ((0.0, 0.0), (1.0, 0.0), (math.nan, 1.0))}, "vertices.2"),
    ({"kind": "prism", "center": None, "radius": None,
      "vertices": tuple((math.cos(a / 300), math.sin(a / 300))
                        for a in range(B.VERTICES_MAX + 1))}, "vertices"),
])
def test_the_store_refuses_what_is_out_of_bounds(changes, field):
    store = ObstacleStore()
    with pytest.raises(ObstacleInvalid) as err:
        store.add(cylinder(**changes), 0.0)
    assert err.value.field == field
    assert store.list(0.0) == [] and store.count("api") == 0


def test_an_obstacle_at_the_bounds_stays_finite_for_a_long_time():
    store = ObstacleStore()
    store.add(cylinder(center=(B.HORIZONTAL_M, -B.HORIZONTAL_M),
                       velocity=(B.OBSTACLE_SPEED_MAX_MPS, 0.0),
                       radius=B.OBSTACLE_RADIUS_MAX_M), 0.0)
    (record,) = store.list(10 * 365 * 86400.0)               # ten years on
    moved = record.to_mpc()
    assert all(math.isfinite(v) for v in (*moved.center, moved.radius))
    assert store.count("api") == 1


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"altitude_m": 1e308}, "altitude_m"),
    ({"altitude_m": math.nan}, "altitude_m"),
    ({"waypoints": (Waypoint((0, 0, -5), 1), Waypoint((1e9, 0, -5), 1))},
     "waypoints.1.position"),
    ({"waypoints": (Waypoint((0, 0, -5), 1), Waypoint((1, 0, -5), 1e308))}, "waypoints.1.speed"),
    ({"waypoints": tuple(Waypoint((i, 0, -5), 1) for i in range(B.WAYPOINTS_MAX + 1))},
     "waypoints"),
    ({"offsets": ((0, 0, 0), (math.inf, 0, 0))}, "formation.offsets.1"),
])
def test_mission_spec_holds_the_same_bounds(kwargs, field):
    base = {"type": "waypoints", "altitude_m": 5.0,
            "waypoints": (Waypoint((0, 0, -5), 1), Waypoint((9, 0, -5), 2))}
    with pytest.raises(MissionSpecError) as err:
        MissionSpec(**{**base, **kwargs})
    assert err.value.field == field
