"""Obstacles: convex prisms in any vertex order, clearance (incl. z bounds), motion, sensing."""

import math

import numpy as np
import pytest

from service.mpc import Cylinder, ObstacleError, Prism, at_time, clearance, sensed
from service.mpc.obstacles import separating_halfspaces, to_segments


def test_prism_vertices_any_order_become_a_ccw_hull():
    square = Prism("sq", ((1, 1), (-1, -1), (1, -1), (-1, 1)))
    v = np.array(square.vertices)
    assert len(v) == 4
    area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    assert area == pytest.approx(4.0)  # positive: counter-clockwise
    # Collinear points on an edge are dropped, not an error.
    assert len(Prism("c", ((0, 0), (1, 0), (2, 0), (2, 2), (0, 2))).vertices) == 4


def test_non_convex_prism_is_rejected():
    with pytest.raises(ObstacleError, match="not convex"):
        Prism("dart", ((0, 0), (4, 0), (4, 4), (2, 1), (0, 4)))
    with pytest.raises(ObstacleError, match="area"):
        Prism("flat", ((0, 0), (1, 1), (2, 2)))


def test_cylinder_clearance_is_signed_horizontal_distance():
    c = Cylinder("c", (2.0, 0.0), 1.0)
    p = np.array([[5.0, 0.0, -100.0], [2.5, 0.0, 0.0], [2.0, 1.0, 3.0]])
    np.testing.assert_allclose(clearance(c, p), [2.0, -0.5, 0.0], atol=1e-12)


def test_prism_clearance_outside_corner_and_inside():
    sq = Prism("sq", ((0, 0), (2, 0), (2, 2), (0, 2)))
    p = np.array([[3.0, 1.0, 0.0], [3.0, 3.0, 0.0], [1.0, 1.5, 0.0]])
    np.testing.assert_allclose(clearance(sq, p), [1.0, math.sqrt(2), -0.5], atol=1e-12)


def test_bounded_obstacle_uses_3d_distance_and_is_clear_above():
    # NED: occupies z in [-10, 0] (ground up to 10 m altitude).
    c = Cylinder("tower", (0.0, 0.0), 1.0, z_min=-10.0, z_max=0.0)
    above = np.array([0.0, 0.0, -12.0])  # 2 m over the top
    assert clearance(c, above) == pytest.approx(2.0)
    corner = np.array([4.0, 0.0, -14.0])  # 3 m out, 4 m up from the top rim
    assert clearance(c, corner) == pytest.approx(5.0)
    inside = np.array([0.5, 0.0, -9.8])  # 0.2 m below the top, 0.5 m from the wall
    assert clearance(c, inside) == pytest.approx(-0.2)
    assert clearance(c, np.array([3.0, 0.0, -5.0])) == pytest.approx(2.0)


def test_moving_obstacles_are_predicted():
    c = Cylinder("m", (0.0, 0.0), 1.0, velocity=(1.0, -2.0))
    moved = at_time(c, 1.5)
    assert moved.center == pytest.approx((1.5, -3.0))
    p = Prism("p", ((0, 0), (1, 0), (0, 1)), velocity=(2.0, 0.0))
    assert np.array(at_time(p, 0.5).vertices)[:, 0].min() == pytest.approx(1.0)
    assert at_time(Cylinder("s", (1.0, 1.0), 1.0), 10.0).center == (1.0, 1.0)


def test_sensed_keeps_only_obstacles_within_range_of_some_drone():
    near = Cylinder("near", (10.0, 0.0), 1.0)
    far = Cylinder("far", (40.0, 0.0), 1.0)
    drones = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    assert [o.id for o in sensed([near, far], drones, 15.0)] == ["near"]
    assert [o.id for o in sensed([near, far], drones, 3.0)] == []


def test_separating_halfspaces_keep_the_obstacle_out():
    for ob in (Cylinder("c", (0.0, 0.0), 1.0), Prism("p", ((-1, -1), (1, -1), (1, 1), (-1, 1)))):
        rng = np.random.default_rng(1)
        pts = rng.uniform(-4, 4, size=(50, 3))
        pts = pts[clearance(ob, pts) > 0.1]
        n, h = separating_halfspaces(ob, pts)
        # The point is on the free side, and every point of the obstacle on the other side.
        assert np.all(np.einsum("pa,pa->p", n, pts) >= h - 1e-12)
        boundary = rng.uniform(-1, 1, size=(200, 2))
        if isinstance(ob, Cylinder):
            boundary /= np.linalg.norm(boundary, axis=1, keepdims=True)
        solid = np.c_[boundary, np.zeros(len(boundary))]
        assert np.all(n @ solid.T <= h[:, None] + 1e-9)


@pytest.mark.parametrize("kwargs", [dict(radius=-1.0), dict(radius=1.0, z_min=1.0, z_max=0.0)])
def test_bad_cylinders_are_rejected(kwargs):
    with pytest.raises(ObstacleError):
        Cylinder("bad", (0.0, 0.0), **kwargs)


def test_to_segments_gives_the_offset_from_the_closest_point_of_each_segment():
    starts = np.array([[0.0, 0.0], [2.0, 0.0], [5.0, 5.0]])
    vectors = np.array([[2.0, 0.0], [0.0, 2.0], [0.0, 0.0]])  # the last one is a point
    points = np.array([[1.0, 1.0], [-1.0, 0.0], [3.0, 3.0]])
    d = to_segments(points, starts, vectors)
    assert d.shape == (3, 3, 2)
    np.testing.assert_allclose(d[0], [[0.0, 1.0], [-1.0, 0.0], [-4.0, -4.0]])  # interior
    np.testing.assert_allclose(d[1, 0], [-1.0, 0.0])  # beyond the start: the start
    np.testing.assert_allclose(d[2, 1], [1.0, 1.0])  # beyond the end: the end
