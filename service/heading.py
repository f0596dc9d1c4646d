"""The formation's heading along a reference, turned within what the vehicles can fly.

Eq. 3 rotates the formation offsets by the heading psi and the flight-path angle gamma of the
reference velocity. Taken literally, the square turns as fast as the velocity's direction does:
at a blended corner of a waypoint leg (1.5 m/s through 90 deg in 1.5 s, peak 1.3 rad/s) a slot
2 m out is asked for r w^2 = 3.6 m/s^2 of centripetal acceleration alone, more than a case2
vehicle's a_max, and the slots run away from the vehicles.

A :class:`HeadingProfile` follows the velocity's (psi, gamma) with a bounded angular rate
``w_max`` and angular acceleration ``alpha_max`` per angle (a rate-limited tracker that brakes
in time: it arrives without overshoot). :func:`turn_limits` picks them so that every slot's
implied acceleration stays within a fraction of a_max: for the slot farthest out (radius r),
``r w_max^2 = r alpha_max = TURN_ACCEL_FRACTION * a_max``, i.e. centripetal and tangential each
at most that fraction, together at most sqrt(2) times it; the rest of a_max is left for the
reference's own acceleration and the tracking.

The profile is a pure function of the reference time, computed once on a fixed grid (extended as
time goes on, so a long mission never pays its whole length at once): the live loop, the
formation-error metric and the offline simulation all see the same heading for the same time.
While the reference rests the heading is held; it starts at the first moving heading (the join
has assembled the formation at it, so a mission starts without a turn).
"""

from __future__ import annotations

import copy
import math

import numpy as np

from service.mpc.formation import rotations_of
from service.reference import Reference

__all__ = ["TURN_ACCEL_FRACTION", "HeadingProfile", "first_heading", "first_rotation",
           "heading_profile", "rotations_of", "turn_limits"]

#: Share of a_max a slot may need for the turn, centripetal and tangential each. Chosen by
#: measurement (``formation-gcs simulate``, polyhedral, no time budget; Eq. 3 literally:
#: case1 0.0716 m, case2 0.2029 m formation RMS): case2 improves at every share tried
#: (0.187-0.200 m for 0.2-1.0; its climb corner no longer stands the square up in 1.5 s);
#: case1 scatters 0.071-0.081 m over shares 0.2-1.0 without a trend (the solver's path, not the
#: heading: 0.0729 / 0.0762 / 0.0811 / 0.0720 at 0.45 / 0.5 / 0.55 / 0.6).
TURN_ACCEL_FRACTION = 0.5
#: Grid of the profile, s (the tracker's step; rotations in between are interpolated).
GRID_S = 0.02
#: Below this reference speed (m/s) the heading is undefined and held.
REST_SPEED = 1e-6
#: Slots closer than this (m) to the reference point need no turn limit.
MIN_RADIUS_M = 1e-3
#: The first moving heading is searched every FIRST_HEADING_STEP_S over the first
#: FIRST_HEADING_SPAN_S (a short first leg is not stepped over), then at FIRST_HEADING_SAMPLES
#: points over the whole reference.
FIRST_HEADING_STEP_S = 0.02
FIRST_HEADING_SPAN_S = 60.0
FIRST_HEADING_SAMPLES = 200


def turn_limits(offsets: np.ndarray, a_max: float,
                fraction: float = TURN_ACCEL_FRACTION) -> tuple[float, float]:
    """(w_max rad/s, alpha_max rad/s^2) keeping every slot's turn within ``fraction * a_max``
    (centripetal r w^2 and tangential r alpha each); (inf, inf) for a formation of no size."""
    if not a_max > 0.0 or not 0.0 < fraction <= 1.0:
        raise ValueError(f"need a_max > 0 and 0 < fraction <= 1, got {a_max}, {fraction}")
    off = np.asarray(offsets, float).reshape(-1, 3)
    radius = float(np.linalg.norm(off, axis=1).max()) if len(off) else 0.0
    if radius < MIN_RADIUS_M:
        return math.inf, math.inf
    a = fraction * a_max
    return math.sqrt(a / radius), a / radius


def _angles(vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """psi, gamma of each velocity, and whether psi / the whole heading is defined."""
    horiz = np.hypot(vel[:, 0], vel[:, 1])
    speed = np.linalg.norm(vel, axis=1)
    psi = np.arctan2(vel[:, 1], vel[:, 0])
    gamma = np.arctan2(-vel[:, 2], horiz)
    return psi, gamma, horiz >= REST_SPEED, speed >= REST_SPEED


def _search_times(reference: Reference) -> np.ndarray:
    duration = max(float(reference.duration), GRID_S)
    fine = np.arange(0.0, min(duration, FIRST_HEADING_SPAN_S), FIRST_HEADING_STEP_S)
    return np.concatenate([fine, np.linspace(0.0, duration, FIRST_HEADING_SAMPLES)])


def first_heading(reference: Reference) -> tuple[float, float] | None:
    """(psi, gamma) of the reference's first motion (psi 0 for a pure climb or descent, as
    service.mpc.formation holds it without a previous heading); None if it never moves."""
    _, vel = reference.sample(np.sort(_search_times(reference)))
    psi, gamma, psi_ok, moving = _angles(vel)
    first = np.flatnonzero(moving)
    if not len(first):
        return None
    k = int(first[0])
    return (float(psi[k]) if psi_ok[k] else 0.0), float(gamma[k])


def first_rotation(reference: Reference) -> np.ndarray:
    """Eq. 3 rotation of the formation once ``reference`` moves (identity if it never does):
    where the join assembles it, and where a :class:`HeadingProfile` starts."""
    first = first_heading(reference)
    if first is None:
        return np.eye(3)
    rotation: np.ndarray = rotations_of(np.array([first[0]]), np.array([first[1]]))[0]
    return rotation


def _step(angle: float, rate: float, target: float, w_max: float, alpha_max: float,
          dt: float) -> tuple[float, float]:
    """One step of the rate- and acceleration-limited tracker of ``target``."""
    error = target - angle
    # The rate that still stops on the target at alpha_max (v^2 = 2 a d), capped at w_max.
    want = math.copysign(min(w_max, math.sqrt(2.0 * alpha_max * abs(error))), error)
    rate += max(-alpha_max * dt, min(alpha_max * dt, want - rate))
    new = angle + rate * dt
    if (target - new) * error <= 0.0 and abs(rate) <= alpha_max * dt:
        return target, 0.0       # arrived: no chatter about the target
    return new, rate


class HeadingProfile:
    """(psi, gamma) of the formation at any reference time, rate- and acceleration-limited."""

    def __init__(self, reference: Reference, w_max: float, alpha_max: float,
                 grid_s: float = GRID_S) -> None:
        if not (w_max > 0.0 and alpha_max > 0.0 and grid_s > 0.0):
            raise ValueError(f"need w_max, alpha_max, grid_s > 0, got {w_max}, {alpha_max}, "
                             f"{grid_s}")
        self.reference = reference
        self.w_max, self.alpha_max, self.grid_s = float(w_max), float(alpha_max), float(grid_s)
        psi0, gamma0 = first_heading(reference) or (0.0, 0.0)
        # The grid so far: (psi, gamma) per row, rows [0, _size) filled; grown by doubling.
        self._grid = np.empty((64, 2))
        self._grid[0] = psi0, gamma0
        self._size = 1
        self._rates = (0.0, 0.0)
        self._target = (psi0, gamma0)   # last defined target (held while it is undefined)

    def continued(self, w_max: float, alpha_max: float) -> HeadingProfile:
        """This profile with other limits from where it has been computed to on: the rows so
        far (flown or planned with the old limits) are kept, so the heading does not jump
        when a_max changes mid-flight, and nothing is recomputed from the mission's start
        (late in a long mission that took ~0.5 s on the control path)."""
        if not (w_max > 0.0 and alpha_max > 0.0):
            raise ValueError(f"need w_max, alpha_max > 0, got {w_max}, {alpha_max}")
        out = copy.copy(self)
        out.w_max, out.alpha_max = float(w_max), float(alpha_max)
        out._grid = self._grid.copy()
        return out

    def _extend(self, t_max: float) -> None:
        """Run the tracker on the grid up to ``t_max`` (at most the reference's end + a turn)."""
        have = self._size - 1
        need = math.ceil(t_max / self.grid_s)
        if need <= have:
            return
        if need + 1 > len(self._grid):
            grown = np.empty((max(2 * len(self._grid), need + 1), 2))
            grown[: self._size] = self._grid[: self._size]
            self._grid = grown
        steps = np.arange(have + 1, need + 1)
        _, vel = self.reference.sample(steps * self.grid_s)
        tpsi, tgamma, psi_ok, moving = _angles(vel)
        psi, gamma = (float(v) for v in self._grid[have])
        out = self._grid[have + 1: need + 1]
        wp, wg = self._rates
        target_psi, target_gamma = self._target
        for m in range(len(steps)):
            if moving[m]:
                target_gamma = float(tgamma[m])
                if psi_ok[m]:
                    # Unwrapped next to the current heading: turn the short way round.
                    target_psi = psi + math.remainder(float(tpsi[m]) - psi, math.tau)
            psi, wp = _step(psi, wp, target_psi, self.w_max, self.alpha_max, self.grid_s)
            gamma, wg = _step(gamma, wg, target_gamma, self.w_max, self.alpha_max, self.grid_s)
            out[m] = psi, gamma
        self._size = need + 1
        self._rates = (wp, wg)
        self._target = (target_psi, target_gamma)

    def angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """psi, gamma (rad) at reference times ``t`` (before 0: the first heading)."""
        t = np.clip(np.atleast_1d(np.asarray(t, float)), 0.0, None)
        if not len(t):
            return np.zeros(0), np.zeros(0)
        self._extend(float(t.max()) + self.grid_s)
        # Linear between the grid's rows (only the rows asked for are read: a tick's cost does
        # not grow with the mission's length).
        x = t / self.grid_s
        i = np.minimum(np.floor(x).astype(np.intp), self._size - 2)
        f = (x - i)[:, None]
        rows = self._grid[i] * (1.0 - f) + self._grid[i + 1] * f
        return rows[:, 0], rows[:, 1]

    def rotations(self, t: np.ndarray) -> np.ndarray:
        """Eq. 3 rotations (T, 3, 3) at reference times ``t``."""
        psi, gamma = self.angles(t)
        return rotations_of(psi, gamma)


class LevelHeading:
    """The heading of a plan flown level and unturned (FlightPlan.level): the identity at every
    time, so that fleet-frame offsets are flown as they are whatever the reference does."""

    def rotations(self, t: np.ndarray) -> np.ndarray:
        """Identity rotations (T, 3, 3) at reference times ``t``."""
        return np.tile(np.eye(3), (len(np.atleast_1d(t)), 1, 1))


LEVEL = LevelHeading()


def heading_profile(reference: Reference, offsets: np.ndarray, a_max: float,
                    previous: HeadingProfile | None = None) -> HeadingProfile | None:
    """The turn-limited heading of ``offsets`` along ``reference`` for vehicles of ``a_max``;
    None when there is nothing to limit (a static reference, whose heading the controller
    holds, or a formation of no size). ``previous``: the profile flown so far along the same
    reference (other limits), continued from where it has got to."""
    w_max, alpha_max = turn_limits(offsets, a_max)
    if not math.isfinite(w_max):
        return None
    if previous is not None and previous.reference is reference:
        return previous.continued(w_max, alpha_max)
    if first_heading(reference) is None:
        return None
    return HeadingProfile(reference, w_max, alpha_max)
