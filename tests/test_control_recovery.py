"""service.control.recovery: an obstacle a drone is too close to (or inside) is cut back to the
part behind the drone, never dropped while something of it is left, never grown."""

import math

import numpy as np
import pytest

from service.control.recovery import EPS_M, recover_start
from service.mpc import Cylinder, Prism, clearance

R_DRONE, MARGIN = 0.3, 0.2
NEED = R_DRONE + MARGIN


def subset(inner, outer, samples: int = 64) -> bool:
    """Every boundary point of ``inner`` lies within ``outer`` (1 mm tolerance)."""
    if isinstance(inner, Cylinder):
        ang = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
        pts = np.stack([inner.center[0] + inner.radius * np.cos(ang),
                        inner.center[1] + inner.radius * np.sin(ang)], axis=1)
    else:
        pts = np.asarray(inner.vertices, float)
    return bool(np.all(clearance(outer, np.column_stack([pts, np.zeros(len(pts))])) <= 1e-3))


def test_far_obstacles_are_untouched():
    obs = [Cylinder("a", (10.0, 0.0), 1.0)]
    out, notes = recover_start(obs, np.array([[0.0, 0.0, -5.0]]), R_DRONE, MARGIN)
    assert out == obs and notes == []


@pytest.mark.parametrize("x", [-0.2, 0.3, 0.9, 1.0, 1.4])   # outside, inside, at the centre
def test_cylinder_is_cut_to_its_far_side(x):
    obs = Cylinder("a", (1.0, 0.0), 0.8)
    pos = np.array([[x, 0.0, -5.0]])
    out, notes = recover_start([obs], pos, R_DRONE, MARGIN)
    assert len(out) == 1 and len(notes) == 1 and "cut back" in notes[0]
    cut = out[0]
    assert clearance(cut, pos)[0] == pytest.approx(NEED + EPS_M, abs=1e-9)
    assert subset(cut, obs)                           # never larger than the real obstacle
    assert cut.radius < obs.radius


@pytest.mark.parametrize("p", [(-0.2, 2.0), (2.0, 2.0), (0.3, 1.0), (3.9, 3.9), (4.2, -0.1)])
def test_prism_is_clipped_behind_the_drone(p):
    box = Prism("b", ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0)))
    pos = np.array([[*p, -5.0]])
    out, notes = recover_start([box], pos, R_DRONE, MARGIN)
    assert len(out) == 1 and "cut back" in notes[0], notes   # not left out, even from inside
    cut = out[0]
    assert clearance(cut, pos)[0] >= NEED + EPS_M - 1e-9
    assert subset(cut, box)


def test_a_drone_inside_is_pushed_out_along_the_shortest_way():
    """From inside near the west face, the remaining obstacle is east of the drone: moving
    deeper (east) is forbidden by the constraints, moving west (out) is free."""
    box = Prism("b", ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0)))
    pos = np.array([[0.5, 2.0, -5.0]])
    (cut,), _ = recover_start([box], pos, R_DRONE, MARGIN)
    xs = np.asarray(cut.vertices)[:, 0]
    assert xs.min() == pytest.approx(0.5 + NEED + EPS_M)
    deeper = np.array([[0.5 + 0.2, 2.0, -5.0]])
    out_way = np.array([[0.5 - 0.2, 2.0, -5.0]])
    assert clearance(cut, deeper)[0] < NEED < clearance(cut, out_way)[0]


def test_several_drones_near_one_obstacle_all_end_up_clear():
    obs = Cylinder("a", (0.0, 0.0), 2.0)
    pos = np.array([[2.1, 0.0, -5.0], [0.0, 1.8, -5.0], [-1.0, -1.0, -5.0], [9.0, 9.0, -5.0]])
    out, _ = recover_start([obs], pos, R_DRONE, MARGIN)
    assert len(out) == 1
    assert np.all(clearance(out[0], pos) >= NEED - 1e-9)
    assert subset(out[0], obs)


def test_only_an_obstacle_with_nothing_behind_the_drone_is_left_out():
    tiny = Cylinder("t", (0.0, 0.0), 0.2)                 # smaller than the clearance itself
    pos = np.array([[0.05, 0.0, -5.0]])
    out, notes = recover_start([tiny], pos, R_DRONE, MARGIN)
    assert out == [] and "left out" in notes[0] and "inside" in notes[0]


def test_a_kept_cut_stops_a_drone_pressing_inwards_from_gaining_on_it():
    """Tick after tick the plan moves the drone as far in as the cut allows; with last tick's
    cut passed back, the face stays put instead of receding EPS_M per tick."""
    box = Prism("b", ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0)))
    for memory in (False, True):
        x = -0.3                                   # 0.3 m west of the box: too close
        previous: dict = {}
        for _ in range(20):
            cuts: dict = {}
            (cut,), _ = recover_start([box], np.array([[x, 2.0, -5.0]]), R_DRONE, MARGIN,
                                      previous if memory else None, cuts)
            face = float(np.asarray(cut.vertices)[:, 0].min())
            x = face - NEED                        # the deepest the plan may go this tick
            previous = cuts
        if memory:
            assert x == pytest.approx(-0.3 + EPS_M)   # gained one EPS_M, once
        else:
            assert x > 0.5                            # crept into the box
    # The drone backs off: the cut grows back with it; far enough away, no cut at all.
    cuts = {}
    out, _ = recover_start([box], np.array([[-0.45, 2.0, -5.0]]), R_DRONE, MARGIN,
                           previous, cuts)
    assert float(np.asarray(out[0].vertices)[:, 0].min()) < -0.45 + NEED + EPS_M + 1e-9
    out, notes = recover_start([box], np.array([[-2.0, 2.0, -5.0]]), R_DRONE, MARGIN,
                               cuts, {})
    assert out == [box] and notes == []


def test_a_kept_cut_is_dropped_when_the_obstacle_was_moved():
    old = Cylinder("a", (1.0, 0.0), 0.8)
    pos = np.array([[0.1, 0.0, -5.0]])
    cuts: dict = {}
    recover_start([old], pos, R_DRONE, MARGIN, None, cuts)
    moved = Cylinder("a", (1.0, 3.0), 0.8)          # PUT /api/obstacles/a elsewhere
    pos2 = np.array([[1.0, 2.5, -5.0]])
    (cut,), _ = recover_start([moved], pos2, R_DRONE, MARGIN, cuts, {})
    assert subset(cut, moved)
