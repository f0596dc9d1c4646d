"""The mission a scenario starts the service with (service.mission.initial)."""

import numpy as np
import pytest

from service.mission.initial import initial_mission
from service.mission.plan import build_mission_plan
from service.scenario import load_scenario


def no_reference(name: str):
    raise AssertionError(f"a waypoints mission loads no scenario reference ({name})")


def test_a_paper_case_is_its_mission_type():
    spec = initial_mission(load_scenario("case2"), 10.0)
    assert spec is not None and spec.type == "case2" and spec.offsets is None


def test_a_waypoint_scenario_is_flown_as_its_own_formation_not_a_ring():
    """swarm64 live: without the scenario's offsets the mission flew a ring of 64 vehicles
    3 m apart (61 m across) into a field 28 m wide; its 8 x 8 grid is what was designed."""
    sc = load_scenario("swarm64")
    spec = initial_mission(sc, 10.0)
    assert spec is not None and spec.type == "waypoints"
    assert spec.offsets is not None and len(spec.offsets) == 64
    np.testing.assert_allclose(np.array(spec.offsets), sc.formation.offsets)
    sysids = tuple(range(1, 65))
    line = np.array([[0.0, 5.0 * i, 0.0] for i in range(64)])
    plan = build_mission_plan(spec, sysids, line, no_reference)
    np.testing.assert_allclose(np.sort(plan.offsets, axis=0),
                               np.sort(sc.formation.offsets, axis=0))
    span = np.ptp(plan.offsets[:, :2], axis=0)
    assert float(span.max()) == pytest.approx(21.0)          # 8 x 8 at 3 m


def test_a_smaller_fleet_flies_the_first_slots_and_a_larger_one_is_told_why_not():
    spec = initial_mission(load_scenario("forest"), 10.0)
    assert spec is not None and spec.offsets is not None and len(spec.offsets) == 16
    plan = build_mission_plan(spec, (1, 2, 3, 4), np.array([[0.0, 5.0 * i, 0.0]
                                                            for i in range(4)]), no_reference)
    assert plan.offsets.shape == (4, 3)
    from service.mission.spec import MissionSpecError
    with pytest.raises(MissionSpecError, match="16 given for a fleet of 20"):
        build_mission_plan(spec, tuple(range(1, 21)),
                           np.array([[0.0, 5.0 * i, 0.0] for i in range(20)]), no_reference)
