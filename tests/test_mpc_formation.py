"""Formation: Eq. 3 rotation and desired states, Eq. 2 Laplacian, consistency of D."""

import math

import numpy as np
import pytest

from service.mpc import FormationError, FormationSpec, desired_states, laplacian
from service.mpc import rotation_from_velocity as rot

TOL = 1e-12


def test_level_flight_east_rotates_offsets_by_90_degrees():
    r = rot(np.array([0.0, 3.0, 0.0]))
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=TOL)  # forward -> east
    np.testing.assert_allclose(r @ [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], atol=TOL)  # right -> south
    np.testing.assert_allclose(r @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=TOL)


def test_climb_rotates_about_y_with_nose_up_in_ned():
    # NED: climbing means v_z < 0; a 30 deg climb heading north.
    v = np.array([math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))])
    r = rot(v)
    fwd = r @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(fwd, v, atol=TOL)
    assert fwd[2] < 0  # the forward offset goes up, i.e. to negative z
    np.testing.assert_allclose(r @ [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], atol=TOL)  # about y
    # A descent pitches the other way.
    assert (rot(v * [1, 1, -1]) @ [1.0, 0.0, 0.0])[2] > 0


@pytest.mark.parametrize("v", [[1, 2, -0.5], [-3, 1, 2], [0.1, -4, 0]])
def test_rotation_is_proper_and_maps_forward_onto_velocity(v):
    v = np.array(v, dtype=float)
    r = rot(v)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r @ [1, 0, 0], v / np.linalg.norm(v), atol=1e-12)
    # The body y axis stays horizontal (no roll).
    assert abs((r @ [0, 1, 0])[2]) < 1e-12


def test_desired_states_rotate_offsets_and_copy_reference_velocity():
    spec = FormationSpec(offsets=np.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    pos = np.array([[0.0, 0.0, -10.0], [0.0, 0.3, -10.0]])
    vel = np.array([[0.0, 3.0, 0.0], [0.0, 3.0, 0.0]])
    xd = desired_states(spec, pos, vel)
    assert xd.shape == (2, 2, 6)
    np.testing.assert_allclose(xd[0, 0, :3], [0.0, 2.0, -10.0], atol=TOL)
    np.testing.assert_allclose(xd[0, 1, :3], [-1.0, 0.0, -10.0], atol=TOL)
    np.testing.assert_allclose(xd[:, :, 3:], np.broadcast_to(vel[:, None], (2, 2, 3)))


def test_heading_is_held_while_the_reference_rests():
    spec = FormationSpec(offsets=np.array([[1.0, 0.0, 0.0]]))
    pos = np.zeros((4, 3))
    vel = np.array([[0.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    xd = desired_states(spec, pos, vel)
    for t in range(4):
        np.testing.assert_allclose(xd[t, 0, :3], [0.0, 1.0, 0.0], atol=TOL)
    # A window entirely at rest uses the held rotation handed over from the previous one.
    held = desired_states(spec, pos, np.zeros((4, 3)), hold=rot(np.array([0.0, 1.0, 0.0])))
    np.testing.assert_allclose(held[:, 0, :3], np.tile([0.0, 1.0, 0.0], (4, 1)), atol=TOL)


def test_laplacian_properties():
    edges = ((0, 1), (1, 2), (2, 3), (3, 0), (0, 2))
    lap = laplacian(4, edges)
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=0)
    np.testing.assert_array_equal(lap, lap.T)
    assert np.min(np.linalg.eigvalsh(lap)) > -1e-12
    assert np.diag(lap).tolist() == [3, 2, 3, 2]
    assert lap[0, 1] == -1 and lap[1, 3] == 0
    # Connected graph: exactly one zero eigenvalue.
    assert np.sum(np.abs(np.linalg.eigvalsh(lap)) < 1e-9) == 1


def test_default_graph_is_a_ring():
    spec = FormationSpec(offsets=np.zeros((4, 3)))
    assert set(spec.edges) == {(0, 1), (1, 2), (2, 3), (0, 3)}
    np.testing.assert_array_equal(laplacian(4, None), laplacian(4, spec.edges))


def test_inconsistent_relative_offsets_name_the_pair_and_vectors():
    offsets = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    d = offsets[None, :, :] - offsets[:, None, :]
    FormationSpec(offsets=offsets, relative=d)  # consistent: accepted
    d[2, 1] = [0.5, 0.5, 0.0]
    with pytest.raises(FormationError, match=r"\(1, 2\)") as err:
        FormationSpec(offsets=offsets, relative=d)
    assert "-1.0, 1.0, 0.0" in str(err.value) and "0.5, 0.5, 0.0" in str(err.value)


@pytest.mark.parametrize("edges", [((0, 0),), ((0, 5),), (("a", 1),)])
def test_bad_edges_are_rejected(edges):
    with pytest.raises(FormationError, match="edges"):
        FormationSpec(offsets=np.zeros((3, 3)), edges=edges)
