"""service.mission.join: CAPT assignment, staged synchronised lines, ground layouts."""

import math

import numpy as np
import pytest

from service.mission import join
from service.mission.plan import ring_offsets
from service.mpc.formation import FormationSpec, desired_states

R_DRONE, MARGIN = 0.3, 0.2
SAFE = 2 * R_DRONE + MARGIN


def line(n: int, gap: float, z: float = -10.0) -> np.ndarray:
    return np.array([[0.0, gap * i, z] for i in range(n)])


def square_goal(centre: np.ndarray) -> np.ndarray:
    return centre + ring_offsets(4, 3.0)


@pytest.mark.parametrize("start", [
    line(4, 9.0),                                            # the ArduCopter SITL line
    line(6, 2.0),                                            # a tight line
    np.array([[0.0, 0.0, -10.0], [1.2, 0.3, -10.0], [0.4, 1.1, -10.0], [1.0, 1.3, -9.0]]),
])
def test_staged_join_keeps_the_capt_bound_all_the_way(start: np.ndarray):
    n = len(start)
    goal = start.mean(axis=0) + ring_offsets(n, 3.0)
    order = join.assign(start, goal)
    assigned = goal[order]
    assert sorted(order) == list(range(n))
    layouts = join.stages(start, assigned)
    assert layouts and np.allclose(layouts[-1], assigned)
    steps = np.diff(np.stack([start, *layouts]), axis=0)
    assert np.linalg.norm(steps, axis=2).max() <= join.JOIN_STEP_M + 1e-9
    sep0 = min(np.linalg.norm(a - b) for i, a in enumerate(start) for b in start[i + 1:])
    sep1 = min(np.linalg.norm(a - b) for i, a in enumerate(assigned) for b in assigned[i + 1:])
    along = join.min_separation_along(start, assigned)
    # Turpin et al. 2014: never below min(start, goal separation) / sqrt(2).
    assert along >= min(sep0, sep1) / math.sqrt(2) - 1e-9
    if sep0 >= SAFE * math.sqrt(2):
        assert along >= SAFE


def test_assignment_is_least_squared_distance_not_index_order():
    start = line(4, 9.0)
    goal = square_goal(start.mean(axis=0))
    order = join.assign(start, goal)
    cost = np.sum((start - goal[order]) ** 2)
    from itertools import permutations
    best = min(np.sum((start - goal[list(p)]) ** 2) for p in permutations(range(4)))
    assert cost == pytest.approx(best)


def test_no_stages_when_already_in_place():
    p = line(3, 3.0)
    assert join.stages(p, p + 0.1) == []


def test_ground_layout_spreads_a_vertical_square_and_keeps_a_flat_one():
    vertical = np.array([[0.0, -1.5, -1.5], [0.0, 1.5, -1.5], [0.0, -1.5, 1.5],
                         [0.0, 1.5, 1.5]])
    spread = join.ground_layout(vertical, SAFE, 3.0)
    assert np.allclose(spread[:, 2], 0.0)
    assert join.horizontal_separation(spread) >= max(SAFE, 3.0) - 1e-9
    flat = ring_offsets(4, 3.0)
    assert np.allclose(join.ground_layout(flat, SAFE, 3.0), flat - flat.mean(axis=0))


def test_descent_offsets_stay_horizontal_under_eq3():
    world = ring_offsets(4, 3.0)
    body = join.body_offsets_for_descent(world)
    vel = np.zeros((21, 3))
    vel[2:, 2] = 0.5                                    # descending, at rest first
    xd = desired_states(FormationSpec(offsets=body), np.zeros((21, 3)), vel)
    for k in (0, 10, 20):
        np.testing.assert_allclose(xd[k, :, :3], world, atol=1e-9)
    # Without the counter-rotation the ring would stand on its edge: vehicles above others.
    naive = desired_states(FormationSpec(offsets=world), np.zeros((21, 3)), vel)[10, :, :3]
    assert join.horizontal_separation(naive) < SAFE


def _fly_staged(start: np.ndarray, goal: np.ndarray, staged: bool) -> float:
    """Closed loop offline: the MPC (polyhedral, inter-vehicle constraints on) flies a lagging
    plant (0.3 s actuator lag, twice the stubs') through the join; minimum separation over
    continuous time."""
    from dataclasses import replace

    from service.mpc import FormationMPC, MPCConfig
    from service.simulation.metrics import separation_report
    from service.simulation.plant import Plant, PlantConfig

    base = MPCConfig()
    cfg = replace(base, avoidance="polyhedral",
                  limits=replace(base.limits, v_max=1.0 if staged else base.limits.v_max))
    point = goal.mean(axis=0)
    x0 = np.hstack([start, np.zeros_like(start)])
    plant = Plant(PlantConfig(actuator_tau=0.3), x0, cfg.dt)
    layouts = join.stages(start, goal) if staged else [goal]
    u = np.zeros((len(start), 3))
    for layout in layouts:
        ctrl = FormationMPC(cfg, FormationSpec(offsets=layout - point))
        ref_pos = np.repeat(point[None, :], cfg.horizon + 1, axis=0)
        ref_vel = np.zeros_like(ref_pos)
        for _ in range(150):
            x = plant.measure()
            if np.linalg.norm(x[:, :3] - layout, axis=1).max() <= 0.4:
                break
            result = ctrl.solve(x, u, ref_pos, ref_vel)
            u = result.u[0] if result.success else -x[:, 3:]      # brake on a failed solve
            plant.step(u)
    return separation_report(plant.trajectory(), R_DRONE)[0]


@pytest.mark.parametrize("start", [
    line(4, 9.0),                                                       # the ArduCopter line
    np.array([[0.0, 0.0, -10.0], [1.2, 0.3, -10.0], [0.4, 1.1, -10.0], [1.0, 1.3, -9.0]]),
])
def test_mpc_flies_the_staged_join_with_the_separation_kept(start: np.ndarray):
    goal = start.mean(axis=0) + ring_offsets(4, 2.0 * 2.0 * math.sin(math.pi / 4))  # case2
    assigned = goal[join.assign(start, goal)]
    assert _fly_staged(start, assigned, staged=True) >= SAFE
    # The assignment is what keeps them apart: slots in index order collide on the way.
    if start[0, 1] == 0.0 and start[1, 1] == 9.0:
        assert _fly_staged(start, goal, staged=False) < SAFE
