"""Continuous-time separation/clearance minima and collision events."""

import math

import numpy as np
import pytest

from service.mpc import Cylinder, Prism
from service.simulation import Trajectory, clearance_report, fleet_metrics, separation_report
from service.simulation.metrics import METRIC_KEYS, formation_report

R = 0.3


def _trajectory(p0: np.ndarray, v0: np.ndarray, accels: np.ndarray, h: float) -> Trajectory:
    """Exact piecewise-quadratic trajectory from initial state and per-segment accelerations."""
    p, v = np.array(p0, float), np.array(v0, float)
    xs = [np.concatenate([p, v], axis=1)]
    for a in accels:
        p = p + v * h + 0.5 * a * h * h
        v = v + a * h
        xs.append(np.concatenate([p, v], axis=1))
    return Trajectory(t=h * np.arange(len(accels) + 1), x=np.array(xs), a=np.array(accels, float))


def test_clearance_minimum_between_samples_is_found() -> None:
    # One straight 1 s segment from (-1, 0.6) to (1, 0.6) past a cylinder at the origin: both
    # endpoints are clear, the middle of the segment is 0.2 m inside the drone radius.
    traj = _trajectory([[-1.0, 0.6, -10.0]], [[2.0, 0.0, 0.0]], np.zeros((1, 1, 3)), 1.0)
    cyl = Cylinder(id="c", center=(0.0, 0.0), radius=0.5)
    endpoint = math.hypot(1.0, 0.6) - 0.5 - R
    assert endpoint > 0.3
    minimum, events = clearance_report(traj, [cyl], R)
    assert minimum == pytest.approx(0.6 - 0.5 - R, abs=1e-3)
    assert events == 1


def test_curved_segment_uses_the_exact_quadratic() -> None:
    # y(s) = s - s^2 peaks at 0.25 mid-segment; a chord between the samples stays at y = 0.
    traj = _trajectory([[0.0, 0.0, 0.0]], [[2.0, 1.0, 0.0]], np.array([[[0.0, -2.0, 0.0]]]), 1.0)
    cyl = Cylinder(id="c", center=(1.0, 0.75), radius=0.3)
    minimum, events = clearance_report(traj, [cyl], R)
    assert minimum == pytest.approx(0.5 - 0.3 - R, abs=1e-3)  # -0.1: a collision
    assert events == 1
    # The chord's closest approach would have been 0.75 - 0.3 - 0.3 = 0.15 (clear).


def test_separation_minimum_between_samples_is_found() -> None:
    # Two drones crossing at right angles mid-segment, 0.14 m apart at the closest.
    p0 = [[-1.0, 0.0, 0.0], [0.2, -1.0, 0.0]]
    v0 = [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0]]
    traj = _trajectory(p0, v0, np.zeros((1, 2, 3)), 1.0)
    assert np.linalg.norm(traj.x[-1, 0, :3] - traj.x[-1, 1, :3]) > 1.0
    minimum, events = separation_report(traj, R)
    # Relative position (2t - 1.2, 1 - 2t) is closest at t = 0.55: (-0.1, 0.1).
    assert minimum == pytest.approx(0.1 * math.sqrt(2), abs=1e-3)
    assert events == 1


def test_moving_obstacle_uses_relative_motion() -> None:
    # A hovering drone; a cylinder sweeps through it between the samples.
    traj = _trajectory([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], np.zeros((1, 1, 3)), 1.0)
    cyl = Cylinder(id="m", center=(-2.0, 0.0), radius=0.5, velocity=(4.0, 0.0))
    minimum, events = clearance_report(traj, [cyl], R)
    assert minimum == pytest.approx(-0.5 - R, abs=2e-2)
    assert events == 1


def test_prism_corner_between_samples() -> None:
    square = Prism(id="p", vertices=((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)))
    # Passes the corner (1, 1) diagonally at 0.25 m distance mid-segment.
    d = 0.25 / math.sqrt(2)
    traj = _trajectory([[1.0 + d - 1.0, 1.0 + d + 1.0, 0.0]], [[2.0, -2.0, 0.0]],
                       np.zeros((1, 1, 3)), 1.0)
    minimum, events = clearance_report(traj, [square], R)
    assert minimum == pytest.approx(0.25 - R, abs=2e-3)
    assert events == 1


def test_collisions_are_counted_as_events() -> None:
    # 40 short segments flying through two cylinders: one event each, however many segments
    # each collision lasts.
    n_seg, h = 40, 0.1
    traj = _trajectory([[-1.0, 0.0, 0.0]], [[2.0, 0.0, 0.0]], np.zeros((n_seg, 1, 3)), h)
    obstacles = [Cylinder(id="a", center=(0.5, 0.1), radius=0.3),
                 Cylinder(id="b", center=(4.5, -0.1), radius=0.3)]
    minimum, events = clearance_report(traj, obstacles, R)
    assert events == 2
    assert minimum == pytest.approx(-0.3 - R + 0.1, abs=1e-3)
    # Leaving and re-entering the same obstacle is two events.
    back = np.zeros((n_seg, 1, 3))
    back[18:22, 0, 0] = -20.0  # brake hard and fly back through the first cylinder
    traj = _trajectory([[-1.0, 0.0, 0.0]], [[2.0, 0.0, 0.0]], back, h)
    _, events_back = clearance_report(traj, obstacles[:1], R)
    assert events_back == 2


def test_clear_flight_reports_no_collision() -> None:
    traj = _trajectory([[0.0, 0.0, 0.0], [0.0, 3.0, 0.0]], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
                       np.zeros((10, 2, 3)), 0.1)
    minimum, events = separation_report(traj, R)
    assert minimum == pytest.approx(3.0) and events == 0
    assert clearance_report(traj, [], R) == (math.inf, 0)


def test_fleet_metrics_completion_and_time_to_goal() -> None:
    h, n_seg = 0.1, 50
    traj = _trajectory([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], np.zeros((n_seg, 1, 3)), h)
    times = traj.t
    states = traj.x.copy()
    # The drone "arrives" within tolerance of its goal (1, 0, 0) from tick 30 on.
    states[:, 0, 0] = np.where(np.arange(n_seg + 1) >= 30, 0.9, 0.0)
    desired = np.tile([1.0, 0.0, 0.0], (n_seg + 1, 1, 1))
    m = fleet_metrics(
        trajectory=traj, tick_times=times, tick_states=states, desired_positions=desired,
        inputs=np.ones((n_seg, 1, 3)), dt=h, obstacles=[], r_drone=R, goal_tolerance_m=0.2,
        solve_times_s=[0.001, 0.002, 0.003], solver_failures=1, fallbacks={"shifted": 1},
    )
    assert m["completed"] is True
    assert m["time_to_goal_s"] == pytest.approx(3.0)
    assert m["formation_error_final_m"] == pytest.approx(0.1)
    assert m["control_effort"] == pytest.approx(3 * n_seg * h)
    assert m["solve_ms_median"] == pytest.approx(2.0)
    assert m["solve_ms_max"] == pytest.approx(3.0)
    assert (m["solver_failures"], m["fallbacks_shifted"], m["ticks"]) == (1, 1, n_seg)
    m_far = fleet_metrics(
        trajectory=traj, tick_times=times, tick_states=traj.x, desired_positions=desired,
        inputs=np.ones((n_seg, 1, 3)), dt=h, obstacles=[], r_drone=R, goal_tolerance_m=0.2,
        solve_times_s=[0.001], solver_failures=0, fallbacks={},
    )
    assert m_far["completed"] is False and m_far["time_to_goal_s"] is None


def test_formation_error_ignores_a_common_translation_and_the_join_trip() -> None:
    times = np.arange(6) * 1.0
    slots = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    desired = np.tile(slots, (6, 1, 1))
    # The whole formation lags 3 m behind: shape intact, so no formation error.
    join, rms = formation_report(times, desired + np.array([3.0, 0.0, 0.0]), desired, 0.5)
    assert join == 0.0 and rms == pytest.approx(0.0, abs=1e-12)
    # Goal-offset start (crossing/swap): drones far from their slots, converging by tick 3, then
    # one drone 0.3 m off its slot for the rest of the run.
    positions = desired.copy()
    positions[:3, 0] += [[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    positions[:3, 1] -= [[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    positions[3:, 2] += [0.3, 0.0, 0.0]
    join, rms = formation_report(times, positions, desired, 0.5)
    assert join == 3.0
    # Drone 2 off by (0.3, 0, 0): after removing the mean (0.1, 0, 0) the errors are 0.1, 0.1,
    # 0.2 m, at each of the 3 ticks from the join on.
    assert rms == pytest.approx(math.sqrt((0.1**2 + 0.1**2 + 0.2**2) / 3))
    never, none = formation_report(times, np.zeros_like(desired), desired, 0.5)  # all at one point
    assert (never, none) == (None, None)


def test_fleet_metrics_reports_shape_error_after_join_and_tracking_error_over_the_run() -> None:
    h, n_seg = 0.1, 50
    traj = _trajectory([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], np.zeros((n_seg, 1, 3)), h)
    desired = np.tile([1.0, 0.0, 0.0], (n_seg + 1, 1, 1))
    m = fleet_metrics(
        trajectory=traj, tick_times=traj.t, tick_states=traj.x, desired_positions=desired,
        inputs=np.ones((n_seg, 1, 3)), dt=h, obstacles=[], r_drone=R, goal_tolerance_m=0.2,
        solve_times_s=[0.001], solver_failures=0, fallbacks={},
    )
    # One drone is always its own formation: joined at once, no shape error; 1 m off its slot.
    assert m["formation_join_s"] == 0.0 and m["formation_error_rms_m"] == 0.0
    assert m["tracking_error_rms_m"] == pytest.approx(1.0)
    for key in METRIC_KEYS:
        assert key in m
