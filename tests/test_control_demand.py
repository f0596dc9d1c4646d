"""service.control.demand: what the mission asks of the control tick."""

import numpy as np

from service.control.demand import IDLE, ControlDemand, FlightPlan
from service.reference import WaypointReference


def _plan() -> FlightPlan:
    ref = WaypointReference(np.array([[0.0, 0.0, -4.0], [10.0, 0.0, -4.0]]), 2.0)
    offsets = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    return FlightPlan(ref, (3, 1, 2), offsets, np.zeros((0, 3)), (0.0, 0.0),
                      np.array([10.0, 0.0, -4.0]))


def test_idle_flies_and_holds_nothing() -> None:
    assert ControlDemand() == IDLE
    assert IDLE.plan is None and not IDLE.send and not IDLE.hold and IDLE.controlled is None


def test_plan_offsets_follow_the_order_asked_for() -> None:
    plan = _plan()
    np.testing.assert_array_equal(plan.offsets_for((1, 2, 3)),
                                  [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert plan.duration == plan.reference.duration > 0
    path = plan.path(5)
    np.testing.assert_allclose(path[0], [0.0, 0.0, -4.0])
    np.testing.assert_allclose(path[-1], [10.0, 0.0, -4.0])
