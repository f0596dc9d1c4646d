"""Reference trajectories: velocity is the derivative of position, speeds per leg, blends, holds."""

import numpy as np
import pytest

from service.reference import (
    GaussianReference,
    Reference,
    ReferenceError,
    WaypointReference,
    reference_window,
)

CASE2 = np.array([[0.0, 0.0, -10.0], [30.0, 0.0, -10.0], [30.0, 0.0, -22.0]])


def _numerical_derivative(ref: Reference, t: np.ndarray, h: float = 1e-4) -> np.ndarray:
    return (ref.sample(t + h)[0] - ref.sample(t - h)[0]) / (2 * h)


@pytest.mark.parametrize(
    "ref",
    [
        WaypointReference(CASE2, [1.5, 1.0], accel=1.0),
        WaypointReference([[0, 0, 0], [5, 5, 0], [5, 5, -5], [0, 10, -5]], 2.0, accel=0.5,
                          start_time=2.0),
        GaussianReference(0.0, 40.0, 6.0, 20.0, 6.0, speed=1.5),
    ],
    ids=["case2", "zigzag", "gaussian"],
)
def test_velocity_is_the_derivative_of_position(ref: Reference) -> None:
    t = np.linspace(-1.0, ref.duration + 3.0, 4001)
    _, vel = ref.sample(t)
    # Central differences are exact for the piecewise quadratics up to the kinks (error <= a h/2).
    assert np.max(np.abs(_numerical_derivative(ref, t) - vel)) < 1e-3


def test_constant_speed_along_each_leg() -> None:
    ref = WaypointReference(CASE2, [1.5, 1.0], accel=1.0)
    # Middle of the horizontal leg: 1.5 m/s north; middle of the climb: 1.0 m/s up (z decreasing).
    t_leg1 = ref.duration * 0.3
    t_leg2 = ref.duration - 6.0
    pos, vel = ref.sample(np.array([t_leg1, t_leg2]))
    np.testing.assert_allclose(vel[0], [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(vel[1], [0.0, 0.0, -1.0], atol=1e-12)
    # Outside the blends the reference lies exactly on the legs.
    assert abs(pos[0, 1]) < 1e-12 and abs(pos[0, 2] + 10.0) < 1e-12
    assert abs(pos[1, 0] - 30.0) < 1e-12


def test_blends_respect_the_acceleration_bound() -> None:
    accel = 0.8
    ref = WaypointReference(CASE2, [1.5, 1.0], accel=accel)
    t = np.linspace(0.0, ref.duration, 20001)
    _, vel = ref.sample(t)
    acc = np.diff(vel, axis=0) / np.diff(t)[:, None]
    assert np.max(np.abs(acc)) <= accel * (1 + 1e-9)
    # The corner's velocity jump (1.5 north -> 1.0 up) is spread over max|dv| / accel seconds.
    moving_both = (np.abs(vel[:, 0]) > 1e-9) & (np.abs(vel[:, 2]) > 1e-9)
    assert np.count_nonzero(moving_both) * (t[1] - t[0]) == pytest.approx(1.5 / accel, rel=1e-3)


def test_holds_at_the_last_waypoint_with_zero_velocity() -> None:
    ref = WaypointReference(CASE2, 1.5)
    pos, vel = ref.sample(np.array([ref.duration, ref.duration + 10.0]))
    np.testing.assert_allclose(pos, [CASE2[-1], CASE2[-1]], atol=1e-9)
    np.testing.assert_array_equal(vel, np.zeros((2, 3)))
    # Just before the end it is still moving.
    assert np.linalg.norm(ref.sample(np.array([ref.duration - 0.5]))[1]) > 0.1


def test_starts_from_rest_at_the_first_waypoint() -> None:
    ref = WaypointReference(CASE2, 1.5, start_time=3.0)
    pos, vel = ref.sample(np.array([0.0, 3.0]))
    np.testing.assert_allclose(pos, [CASE2[0], CASE2[0]], atol=1e-12)
    np.testing.assert_array_equal(vel, np.zeros((2, 3)))


def test_single_waypoint_is_static() -> None:
    ref = WaypointReference([[1.0, 2.0, -3.0]])
    pos, vel = ref.sample(np.linspace(0, 10, 5))
    np.testing.assert_array_equal(pos, np.tile([1.0, 2.0, -3.0], (5, 1)))
    np.testing.assert_array_equal(vel, 0.0)
    assert ref.duration == 0.0


def test_gaussian_follows_its_curve_at_constant_speed() -> None:
    ref = GaussianReference(0.0, 40.0, 6.0, 20.0, 6.0, speed=1.5, altitude=12.0, accel=1.0)
    t = np.linspace(2.0, ref.duration - 2.0, 500)  # cruise phase
    pos, vel = ref.sample(t)
    expected_y = 6.0 * np.exp(-((pos[:, 0] - 20.0) ** 2) / (2 * 36.0))
    np.testing.assert_allclose(pos[:, 1], expected_y, atol=1e-12)
    np.testing.assert_allclose(pos[:, 2], -12.0)
    np.testing.assert_allclose(np.linalg.norm(vel, axis=1), 1.5, atol=1e-12)
    end_pos, end_vel = ref.sample(np.array([ref.duration + 1.0]))
    assert end_pos[0, 0] == pytest.approx(40.0, abs=1e-6)
    np.testing.assert_array_equal(end_vel, 0.0)
    # The whole arc takes length / speed plus one accel/brake phase (speed / accel).
    assert ref.duration == pytest.approx(ref.length / 1.5 + 1.5 / 1.0, rel=1e-9)


def test_reference_window_samples_the_horizon() -> None:
    ref = WaypointReference(CASE2, 1.5)
    pos, vel = reference_window(ref, 4.0, 0.1, 20)
    assert pos.shape == (21, 3) and vel.shape == (21, 3)
    p2, v2 = ref.sample(4.0 + 0.1 * np.arange(21))
    np.testing.assert_array_equal(pos, p2)
    np.testing.assert_array_equal(vel, v2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"waypoints": [[0, 0], [1, 1]]}, "shape"),
        ({"waypoints": [[0, 0, 0], [1, 0, 0]], "speeds": 0.0}, "speeds"),
        ({"waypoints": [[0, 0, 0], [0, 0, 0]]}, "differ"),
        ({"waypoints": [[0, 0, 0], [1, 0, 0]], "accel": -1.0}, "accel"),
    ],
)
def test_invalid_waypoints_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ReferenceError, match=match):
        WaypointReference(**kwargs)
