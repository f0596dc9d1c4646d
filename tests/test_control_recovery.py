"""service.control.recovery: obstacles a drone is already too close to are shrunk, not fatal."""

import numpy as np

from service.control.recovery import recover_start
from service.mpc import Cylinder, Prism, clearance


def test_far_obstacles_are_untouched():
    obs = [Cylinder("a", (10.0, 0.0), 1.0)]
    out, notes = recover_start(obs, np.array([[0.0, 0.0, -5.0]]), 0.3, 0.2)
    assert out == obs and notes == []


def test_too_close_cylinder_shrinks_to_just_clear():
    obs = [Cylinder("a", (1.0, 0.0), 0.8)]          # drone 0.2 m from its surface
    pos = np.array([[0.0, 0.0, -5.0]])
    out, notes = recover_start(obs, pos, 0.3, 0.2)
    assert len(out) == 1 and out[0].radius < 0.8 and "shrunk" in notes[0]
    assert clearance(out[0], pos)[0] >= 0.5 - 1e-9     # r_drone + margin clear now


def test_prism_shrinks_about_its_centroid_or_is_left_out():
    box = Prism("b", ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0)))
    pos = np.array([[-0.2, 2.0, -5.0]])
    out, _ = recover_start([box], pos, 0.3, 0.2)
    assert len(out) == 1 and clearance(out[0], pos)[0] >= 0.5 - 1e-9
    inside = np.array([[2.0, 2.0, -5.0]])             # at the centroid: cannot be shrunk clear
    out, notes = recover_start([box], inside, 0.3, 0.2)
    assert out == [] and "left out" in notes[0]
