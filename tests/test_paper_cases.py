"""Paper Case 1 and Case 2 (Sec. IV, Fig. 3-6) in closed loop with every avoidance method.

Each run is simulated once (module-scoped fixture) and must: complete (every drone within the goal
tolerance of its final formation position), have zero collision events, keep clearance >= 0 and
separation >= 2 R_drone in continuous time (between the samples too), end with a final formation
error below FINAL_ERROR_M, start in formation (joined at t = 0) and keep the RMS shape error
below RMS_ERROR_M, as well as the RMS tracking error (the formation is broken only to avoid
obstacles, as in the paper).
"""

import math

import pytest
from conftest import (
    RMS_ERROR_M,
    assert_clear_in_continuous_time,
    assert_completed_without_collision,
    assert_formation_kept,
)

from service.mpc import AVOIDANCE_METHODS
from service.scenario import load_scenario
from service.simulation import simulate

# The NLP methods (IPOPT) take tens of seconds per run: marked slow so that a quick local run
# can deselect them (-m "not slow"); CI runs everything. Both formation methods are compared on
# Case 2 with the two hard-constraint methods.
_SLOW = pytest.mark.slow
RUNS = [
    pytest.param((case, method, formation), marks=() if method == "polyhedral" else _SLOW,
                 id="-".join(filter(None, (case, method, formation))))
    for case, method, formation in (
        [("case1", m, None) for m in AVOIDANCE_METHODS]
        + [("case2", m, None) for m in AVOIDANCE_METHODS]
        + [("case2", m, "consensus") for m in ("polyhedral", "explicit")]
    )
]


@pytest.fixture(scope="module", params=RUNS)
def run(request):
    case, method, formation = request.param
    # No solve budget: these check what each method flies, not how fast this machine is (with
    # the default budget a loaded machine cuts solves short and flies checked partial plans).
    scenario = load_scenario(case, avoidance=method, formation=formation,
                             time_budget_s=math.inf)
    return scenario, simulate(scenario)


def test_completes_without_collision(run) -> None:
    scenario, result = run
    assert_completed_without_collision(scenario, result.metrics)


def test_continuous_time_clearance_and_separation(run) -> None:
    scenario, result = run
    assert_clear_in_continuous_time(scenario, result.metrics)


def test_formation_is_kept(run) -> None:
    _, result = run
    m = result.metrics
    assert_formation_kept(m)
    assert m["formation_join_s"] == 0.0, m  # both cases start on the formation
    assert m["tracking_error_rms_m"] < RMS_ERROR_M, m


def test_obstacles_were_actually_in_the_way(run) -> None:
    # Guard against a scenario that passes trivially: the fleet came within 1 m of an obstacle
    # surface (a run that ignored them would collide, see the plain-tracking check below).
    _, result = run
    assert result.metrics["min_clearance_m"] < 1.0


@pytest.mark.parametrize("case", ["case1", "case2"])
def test_obstacles_block_the_unavoided_path(case) -> None:
    """The same run with the obstacles removed from the controller's view collides."""
    scenario = load_scenario(case)

    class Blind:
        def __init__(self) -> None:
            from service.mpc import FormationMPC

            self.inner = FormationMPC(scenario.mpc, scenario.formation)

        def reset(self) -> None:
            self.inner.reset()

        def solve(self, x0, u_prev, ref_pos, ref_vel, obstacles=(), warm=None):
            return self.inner.solve(x0, u_prev, ref_pos, ref_vel, (), warm=warm)

    assert simulate(scenario, controller=Blind()).metrics["obstacle_collisions"] > 0
