"""Virtual reference trajectories for the formation's reference point (paper Sec. II-B, IV).

All trajectories are in the fleet NED frame (z down, altitude = -z) and are pure functions of time:
``sample(t)`` returns the reference point's position and velocity, with the velocity exactly the
time derivative of the position (tested numerically).

Two kinds are provided:

* :class:`WaypointReference` - straight legs between waypoints, a constant speed per leg. The
  velocity would jump at every waypoint (and at the start and the end); each jump is replaced by a
  *linear velocity blend* of duration ``T = max_axis |dv| / accel`` centred on the unblended corner
  time, so the reference acceleration never exceeds ``accel`` per axis (a parabolic blend, as in
  LSPB trajectories). A centred linear blend integrates to exactly the same displacement as the
  unblended corner, so outside the blends the reference lies exactly on the legs; inside a blend it
  cuts the corner by at most ``|dv| T / 8``. The start blend begins at ``start_time`` (the reference
  leaves the first waypoint from rest) and the end blend brings it to rest exactly on the last
  waypoint, where it holds with zero velocity. If two blends would overlap (a short leg or a small
  ``accel``), each blend is shortened to fit and the acceleration bound is exceeded on that corner.
* :class:`GaussianReference` - paper Case 1: the horizontal curve
  ``y = y0 + A exp(-(x - xc)^2 / (2 s^2))`` traversed at a constant along-track speed (the velocity
  is the curve's tangent scaled by the speed), accelerating from rest and braking to rest at the
  ends with ``accel`` along the track.

A single waypoint gives a static reference (used by the ``swap`` and ``crossing`` scenarios).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "GaussianReference",
    "Reference",
    "ReferenceError",
    "WaypointReference",
    "reference_window",
]


class ReferenceError(ValueError):
    """A reference trajectory was given inconsistent parameters."""


@runtime_checkable
class Reference(Protocol):
    """A virtual reference point trajectory in fleet NED."""

    duration: float  # seconds until the end point is reached (then it holds with zero velocity)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, 3) and velocities (T, 3) at times ``t`` (T,)."""
        ...


def _ramp_integral(t: np.ndarray, begin: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Value of a unit ramp starting at ``begin`` lasting ``length`` (0 -> 1), and its integral."""
    s = t - begin
    if length <= 0.0:
        step = (s >= 0.0).astype(float)
        return step, np.maximum(s, 0.0)
    ramp = np.clip(s / length, 0.0, 1.0)
    inside = np.where(s <= length, s * s / (2.0 * length), s - length / 2)
    integral = np.where(s <= 0.0, 0.0, inside)
    return ramp, integral


@dataclass(frozen=True)
class _Blend:
    begin: float  # s
    length: float  # s
    dv: np.ndarray  # (3,) velocity change, m/s


class WaypointReference:
    """Constant speed per leg between 3D waypoints, corners blended (see the module docstring).

    Args:
        waypoints: (M, 3) NED positions, M >= 1 (M == 1 is a static reference).
        speeds: one speed per leg (M - 1,) or a single speed for every leg, m/s, > 0.
        start_time: when the reference leaves the first waypoint, s.
        accel: per-axis acceleration used to blend velocity changes, m/s², > 0.
    """

    def __init__(
        self,
        waypoints: np.ndarray,
        speeds: np.ndarray | float = 1.0,
        start_time: float = 0.0,
        accel: float = 1.0,
    ) -> None:
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 1:
            raise ReferenceError(f"waypoints must have shape (M, 3) with M >= 1, got {wp.shape}")
        if not np.all(np.isfinite(wp)):
            raise ReferenceError("waypoints must be finite")
        n_legs = wp.shape[0] - 1
        sp = np.broadcast_to(np.asarray(speeds, dtype=float), (n_legs,)).copy()
        if n_legs and (not np.all(np.isfinite(sp)) or np.any(sp <= 0.0)):
            raise ReferenceError(f"leg speeds must be finite and > 0, got {sp.tolist()}")
        if not accel > 0.0:
            raise ReferenceError(f"accel must be > 0, got {accel}")
        lengths = np.linalg.norm(np.diff(wp, axis=0), axis=1)
        if np.any(lengths <= 0.0):
            raise ReferenceError("consecutive waypoints must differ")
        self.waypoints = wp
        self.speeds = sp
        self.start_time = float(start_time)
        self.accel = float(accel)

        # Unblended profile: leg k runs at velocity vel[k] over [t_k, t_k+1]; rest before and after.
        leg_time = lengths / sp if n_legs else np.zeros(0)
        vel = np.zeros((n_legs + 2, 3))
        if n_legs:
            vel[1:-1] = (np.diff(wp, axis=0) / lengths[:, None]) * sp[:, None]
        dv = np.diff(vel, axis=0)  # (n_legs + 1, 3): jumps at the start, the corners, the end
        raw = np.max(np.abs(dv), axis=1) / self.accel
        # Neighbouring blends share a leg: each may use at most the whole of the shorter leg next to
        # it (half a blend lies on each side), so they never overlap.
        room = np.full(n_legs + 1, np.inf)
        if n_legs:
            room[1:] = np.minimum(room[1:], leg_time)
            room[:-1] = np.minimum(room[:-1], leg_time)
        length = np.minimum(raw, room)
        # The start blend begins at start_time, so the unblended start is half a blend later.
        corner = np.empty(n_legs + 1)
        corner[0] = self.start_time + (length[0] / 2 if n_legs else 0.0)
        if n_legs:
            corner[1:] = corner[0] + np.cumsum(leg_time)
        self._blends = [
            _Blend(begin=float(c - ln / 2), length=float(ln), dv=d)
            for c, ln, d in zip(corner, length, dv, strict=True)
            if np.any(d != 0.0)
        ]
        self.duration = float(corner[-1] + length[-1] / 2) if n_legs else self.start_time

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        pos = np.broadcast_to(self.waypoints[0], (t.size, 3)).copy()
        vel = np.zeros((t.size, 3))
        for b in self._blends:
            ramp, integral = _ramp_integral(t, b.begin, b.length)
            vel += ramp[:, None] * b.dv
            pos += integral[:, None] * b.dv
        return pos, vel


class GaussianReference:
    """Paper Case 1: a Gaussian-like horizontal curve at constant along-track speed.

    The curve is ``y(x) = y0 + amplitude * exp(-(x - x_center)^2 / (2 sigma^2))`` for x from
    ``x_start`` to ``x_end`` at ``z = -altitude``. The along-track distance follows a trapezoidal
    profile (accelerate from rest with ``accel``, cruise at ``speed``, brake to rest at the end);
    the velocity is the along-track speed times the unit tangent, i.e. the derivative of the curve.
    """

    def __init__(
        self,
        x_start: float,
        x_end: float,
        amplitude: float,
        x_center: float,
        sigma: float,
        speed: float,
        altitude: float = 10.0,
        y0: float = 0.0,
        start_time: float = 0.0,
        accel: float = 1.0,
    ) -> None:
        if not x_end > x_start:
            raise ReferenceError(f"x_end ({x_end}) must exceed x_start ({x_start})")
        if not sigma > 0.0:
            raise ReferenceError(f"sigma must be > 0, got {sigma}")
        if not speed > 0.0:
            raise ReferenceError(f"speed must be > 0, got {speed}")
        if not accel > 0.0:
            raise ReferenceError(f"accel must be > 0, got {accel}")
        self.x_start, self.x_end = float(x_start), float(x_end)
        self.amplitude, self.x_center, self.sigma = float(amplitude), float(x_center), float(sigma)
        self.speed, self.altitude, self.y0 = float(speed), float(altitude), float(y0)
        self.start_time, self.accel = float(start_time), float(accel)
        # Arc length s(x) on a fine grid (trapezoid rule on the exact |dr/dx|), inverted by
        # interpolation: x(s) is smooth, so the grid error is far below a millimetre.
        self._x_grid = np.linspace(self.x_start, self.x_end, 20001)
        ds_dx = np.sqrt(1.0 + self._dy_dx(self._x_grid) ** 2)
        self._s_grid = np.concatenate(
            ([0.0], np.cumsum(0.5 * (ds_dx[1:] + ds_dx[:-1]) * np.diff(self._x_grid)))
        )
        self.length = float(self._s_grid[-1])
        # Trapezoidal along-track profile; a triangle if the track is too short to reach speed.
        t_acc = self.speed / self.accel
        if self.accel * t_acc * t_acc > self.length:
            t_acc = float(np.sqrt(self.length / self.accel))
        self._t_acc = t_acc
        self._v_top = self.accel * t_acc
        self._t_cruise = (self.length - self.accel * t_acc * t_acc) / self._v_top
        self.duration = self.start_time + 2 * t_acc + self._t_cruise

    def _y(self, x: np.ndarray) -> np.ndarray:
        g = np.exp(-((x - self.x_center) ** 2) / (2 * self.sigma**2))
        return self.y0 + self.amplitude * g

    def _dy_dx(self, x: np.ndarray) -> np.ndarray:
        g = np.exp(-((x - self.x_center) ** 2) / (2 * self.sigma**2))
        return -self.amplitude * g * (x - self.x_center) / self.sigma**2

    def _along_track(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.clip(t - self.start_time, 0.0, None)
        a, ta, tc, v = self.accel, self._t_acc, self._t_cruise, self._v_top
        s_acc = 0.5 * a * ta * ta
        t_dec = tau - ta - tc
        s_braking = s_acc + v * tc + v * t_dec - 0.5 * a * t_dec**2
        s_cruise = np.where(t_dec <= 0.0, s_acc + v * (tau - ta), s_braking)
        s = np.where(tau <= ta, 0.5 * a * tau**2, s_cruise)
        sdot = np.where(tau <= ta, a * tau, np.where(t_dec <= 0.0, v, v - a * t_dec))
        done = tau >= 2 * ta + tc
        return np.where(done, self.length, s), np.where(done, 0.0, sdot)

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        s, sdot = self._along_track(t)
        x = np.interp(s, self._s_grid, self._x_grid)
        slope = self._dy_dx(x)
        norm = np.sqrt(1.0 + slope**2)
        pos = np.stack([x, self._y(x), np.full_like(x, -self.altitude)], axis=1)
        vel = np.stack([sdot / norm, sdot * slope / norm, np.zeros_like(x)], axis=1)
        return pos, vel


def reference_window(
    ref: Reference, t0: float, dt: float, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """The reference at steps 0..K of an MPC horizon starting at ``t0``: pos, vel (K + 1, 3)."""
    if horizon < 0 or dt <= 0.0:
        raise ReferenceError(f"need horizon >= 0 and dt > 0, got horizon={horizon}, dt={dt}")
    return ref.sample(t0 + dt * np.arange(horizon + 1))
