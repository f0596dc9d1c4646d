"""service.control.memory: the plan carried between ticks and a late solve adopted."""

import numpy as np

from service.control.memory import PlanMemory
from service.control.solver import SolveOutcome
from service.mpc import MPCResult

K, N = 6, 2


def plan(success=True):
    u = np.zeros((K, N, 3))
    u[:, :, 0] = np.arange(K)[:, None]
    x = np.zeros((K + 1, N, 6))
    return MPCResult(success, "ok", "t", u, x, 0.0, 0.001, 0.0, 1, 0, 0, dt=0.1)


def test_a_late_solve_that_lands_is_adopted_advanced_to_now():
    mem = PlanMemory(late_tick=(4, (1, 2)))
    assert mem.adopt_late(SolveOutcome(plan(), None, False), 7, (1, 2))
    assert mem.age == 2 and mem.ids == (1, 2)          # solved for tick 4, flown from tick 6
    np.testing.assert_array_equal(mem.plan.u[0, :, 0], [2, 2])
    assert mem.late_tick is None


def test_a_late_solve_for_other_vehicles_or_failed_is_only_counted():
    for outcome, ids in ((SolveOutcome(plan(), None, False), (1, 3)),
                         (SolveOutcome(plan(success=False), None, False), (1, 2)),
                         (SolveOutcome(None, "boom", False), (1, 2))):
        mem = PlanMemory(late_tick=(4, (1, 2)))
        assert mem.adopt_late(outcome, 5, ids)
        assert mem.plan is None
    assert not PlanMemory().adopt_late(SolveOutcome(plan(), None, False), 5, (1, 2))


def test_another_vehicle_set_forgets_the_plan():
    mem = PlanMemory(plan=plan(), age=1, ids=(1, 2), failures=3)
    mem.for_vehicles((1, 2))
    assert mem.plan is not None
    mem.for_vehicles((1,))
    assert mem.plan is None and mem.failures == 0
    mem.u_prev[2] = np.ones(3)
    np.testing.assert_array_equal(mem.inputs_before((1, 2)), [[0, 0, 0], [1, 1, 1]])
