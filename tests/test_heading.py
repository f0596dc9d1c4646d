"""The turn-limited formation heading (service.heading): within the rate and acceleration that
keep every slot's turn inside a fraction of a_max, held at rest, the same for any query order."""

import math

import numpy as np
import pytest

from service.heading import (
    TURN_ACCEL_FRACTION,
    HeadingProfile,
    first_rotation,
    heading_profile,
    rotations_of,
    turn_limits,
)
from service.mpc import rotation_from_velocity
from service.mpc.formation import rotations_along
from service.reference import WaypointReference

SQUARE = np.array([[1.41, 1.41, 0.0], [-1.41, 1.41, 0.0], [-1.41, -1.41, 0.0], [1.41, -1.41, 0.0]])
A_MAX = 3.0
# North 10 m, then east 10 m: a 90 deg corner, blended over 1.5 s at 1 m/s^2.
CORNER = WaypointReference(np.array([[0.0, 0.0, -10.0], [10.0, 0.0, -10.0], [10.0, 10.0, -10.0]]),
                           1.5, accel=1.0)


def test_turn_limits_keep_the_outer_slot_within_the_fraction_of_a_max() -> None:
    w, alpha = turn_limits(SQUARE, A_MAX)
    r = float(np.linalg.norm(SQUARE, axis=1).max())
    assert r * w * w == pytest.approx(TURN_ACCEL_FRACTION * A_MAX)
    assert r * alpha == pytest.approx(TURN_ACCEL_FRACTION * A_MAX)
    assert turn_limits(np.zeros((3, 3)), A_MAX) == (math.inf, math.inf)
    with pytest.raises(ValueError, match="a_max > 0"):
        turn_limits(SQUARE, 0.0)


def slot_turn_acceleration(profile: HeadingProfile, t: np.ndarray) -> np.ndarray:
    """|d^2/dt^2 (R(t) offset)| of every slot (the turn's share of its acceleration), (T, N)."""
    slots = np.einsum("tab,nb->tna", profile.rotations(t), SQUARE)
    dt = t[1] - t[0]
    acc = (slots[2:] - 2.0 * slots[1:-1] + slots[:-2]) / (dt * dt)
    return np.linalg.norm(acc, axis=-1)


def test_a_corner_turns_the_formation_within_the_limits_and_ends_on_the_new_heading() -> None:
    profile = heading_profile(CORNER, SQUARE, A_MAX)
    assert profile is not None
    t = np.arange(0.0, CORNER.duration + 10.0, 0.02)
    psi, _ = profile.angles(t)
    rate = np.diff(psi) / 0.02
    assert np.max(np.abs(rate)) <= profile.w_max * 1.001
    assert np.max(np.abs(np.diff(rate) / 0.02)) <= profile.alpha_max * 1.01
    # Centripetal and tangential each within the fraction: together within sqrt(2) of it.
    worst = float(slot_turn_acceleration(profile, t).max())
    assert worst <= math.sqrt(2.0) * TURN_ACCEL_FRACTION * A_MAX * 1.02, worst
    assert psi[0] == pytest.approx(0.0) and psi[-1] == pytest.approx(math.pi / 2)
    # Eq. 3 taken literally turns the slot several times harder at that corner.
    _, vel = CORNER.sample(t)
    eq3 = rotations_along(vel)
    slots = np.einsum("tab,nb->tna", eq3, SQUARE)
    literal = np.linalg.norm((slots[2:] - 2 * slots[1:-1] + slots[:-2]) / 0.02**2, axis=-1)
    assert float(literal.max()) > 3.0 * worst


def test_the_mission_starts_on_its_first_heading_and_holds_it_at_rest() -> None:
    ref = WaypointReference(np.array([[0.0, 0.0, -10.0], [-5.0, -5.0, -10.0]]), 1.0,
                            start_time=2.0)
    profile = heading_profile(ref, SQUARE, A_MAX)
    assert profile is not None
    first = rotation_from_velocity(np.array([-1.0, -1.0, 0.0]))
    for t in (0.0, 1.0, 2.5, ref.duration + 5.0):   # before, while and after it moves
        np.testing.assert_allclose(profile.rotations(np.array([t]))[0], first, atol=1e-9)


def test_a_static_reference_or_a_point_formation_has_no_profile() -> None:
    assert heading_profile(WaypointReference(np.array([[1.0, 2.0, -3.0]])), SQUARE, A_MAX) is None
    assert heading_profile(CORNER, np.zeros((4, 3)), A_MAX) is None


def test_the_heading_is_a_function_of_time_whatever_the_order_it_is_asked_in() -> None:
    t = np.linspace(0.0, CORNER.duration + 6.0, 301)
    ahead = heading_profile(CORNER, SQUARE, A_MAX)
    stepwise = heading_profile(CORNER, SQUARE, A_MAX)
    assert ahead is not None and stepwise is not None
    far = ahead.rotations(t[::-1])[::-1]           # the whole span at once, latest first
    near = np.concatenate([stepwise.rotations(t[i:i + 7]) for i in range(0, len(t), 7)])
    np.testing.assert_allclose(far, near, atol=1e-12)


def test_a_climb_pitches_the_formation_up_gradually_keeping_its_yaw() -> None:
    ref = WaypointReference(np.array([[0.0, 0.0, -10.0], [0.0, 10.0, -10.0],
                                      [0.0, 10.0, -20.0]]), 1.5, accel=1.0)
    profile = heading_profile(ref, SQUARE, A_MAX)
    assert profile is not None
    t = np.arange(0.0, ref.duration + 8.0, 0.02)
    psi, gamma = profile.angles(t)
    np.testing.assert_allclose(psi, math.pi / 2, atol=1e-9)   # east, also while climbing
    assert gamma[-1] == pytest.approx(math.pi / 2)
    assert np.max(np.abs(np.diff(gamma))) <= profile.w_max * 0.02 * 1.001
    np.testing.assert_allclose(profile.rotations(t[-1:])[0],
                               rotations_of(np.array([math.pi / 2]), np.array([math.pi / 2]))[0])


def test_the_first_heading_of_a_long_mission_is_its_first_legs_even_a_short_one() -> None:
    """The join assembles the formation where the profile starts (first_rotation): a short
    first leg of a long mission must not be stepped over by a coarse search."""
    ref = WaypointReference(np.array([[0.0, 0.0, -10.0], [0.6, 0.0, -10.0],
                                      [0.6, 600.0, -10.0]]), 1.5)
    assert ref.duration > 300.0
    np.testing.assert_allclose(first_rotation(ref), np.eye(3), atol=1e-9)    # north
    profile = heading_profile(ref, SQUARE, A_MAX)
    assert profile is not None
    np.testing.assert_allclose(profile.rotations(np.array([0.0]))[0], first_rotation(ref))
    assert first_rotation(WaypointReference(np.array([[1.0, 2.0, -3.0]]))).tolist() == \
        np.eye(3).tolist()


class CountingReference:
    """CORNER, counting the reference times the profile samples."""

    def __init__(self) -> None:
        self.sampled = 0

    def __getattr__(self, name: str):
        return getattr(CORNER, name)

    def sample(self, t: np.ndarray):
        self.sampled += len(np.atleast_1d(t))
        return CORNER.sample(t)


def test_another_a_max_mid_flight_continues_the_heading_flown_so_far() -> None:
    """An operator's new a_max mid-turn: the heading already flown and planned is kept (no
    jump back to a profile computed afresh), the new limits apply from there, and nothing is
    recomputed from the mission's start (late in a long mission that stalled a tick ~0.5 s)."""
    ref = CountingReference()
    fast = heading_profile(ref, SQUARE, A_MAX)  # type: ignore[arg-type]
    assert fast is not None
    t_switch = 11.0                               # inside the corner's turn
    psi_fast, _ = fast.angles(np.arange(0.0, t_switch, 0.02))
    sampled = ref.sampled
    slow = heading_profile(ref, SQUARE, A_MAX / 4.0, previous=fast)  # type: ignore[arg-type]
    assert slow is not None and slow.w_max < fast.w_max
    assert ref.sampled == sampled                 # nothing recomputed
    t = np.arange(0.0, CORNER.duration + 20.0, 0.02)
    psi, _ = slow.angles(t)
    np.testing.assert_array_equal(psi[: len(psi_fast)], psi_fast)
    rate = np.diff(psi) / 0.02
    assert np.max(np.abs(rate[len(psi_fast) + 5:])) <= slow.w_max * 1.001
    assert psi[-1] == pytest.approx(math.pi / 2)
    # Afresh, the slow profile would be somewhere else at the switch: a jump of the formation.
    afresh = heading_profile(CORNER, SQUARE, A_MAX / 4.0)
    assert afresh is not None
    jump = abs(float(afresh.angles(np.array([t_switch]))[0][0]) - float(psi[len(psi_fast)]))
    assert jump > 0.05, jump
