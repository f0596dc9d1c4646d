"""Pure point-mass physics of one stub vehicle: no sockets, no clock, plain floats for speed.

State ``p, v`` (local NED, m and m/s) and the *achieved* acceleration ``a``. The commanded net
acceleration ``c`` (gravity already compensated, as with PX4/ArduPilot acceleration setpoints:
``c = 0`` holds the current velocity) is tracked through a first-order lag,
``da/dt = (c - a) / tau``. With ``c`` held over a step of length ``h`` this integrates exactly
(zero-order hold of the command, ``E = exp(-h / tau)``)::

    a(h) = c + (a0 - c) E
    v(h) = v0 + c h + (a0 - c) tau (1 - E)
    p(h) = p0 + v0 h + c h^2 / 2 + (a0 - c) tau (h - tau (1 - E))

so a constant command reproduces the analytic lag response to rounding, whatever ``h``. A constant
wind disturbance ``d = wind_drag_per_s * wind_ned`` adds ``d h`` and ``d h^2 / 2`` while airborne.
Limits: ``|c| <= a_max`` (the command is scaled down, keeping its direction), ``|v| <= v_max``.
Ground contact: local ``z <= 0`` (the ground is the home altitude); on the ground a vehicle that is
not commanded upward does not slide (skids), so ``landed`` means on the ground and nearly at rest.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

GRAVITY = 9.80665
WIND_DRAG_PER_S = 0.2
"""Disturbance acceleration per m/s of wind (a 5 m/s wind pushes with 1 m/s²)."""

ON_GROUND_Z_M = -0.05
"""Altitudes below 5 cm count as on the ground."""

LANDED_SPEED = 0.3


@dataclass(frozen=True)
class DynamicsParams:
    """Parameters of :class:`PointMass`; ``dt`` is the physics step (1 / physics_hz)."""

    tau_s: float = 0.15
    a_max: float = 8.0
    v_max: float = 12.0
    dt: float = 1.0 / 200.0
    wind_ned: Vec3 = (0.0, 0.0, 0.0)
    wind_drag_per_s: float = WIND_DRAG_PER_S


class PointMass:
    """3D point mass with first-order acceleration tracking, limits and ground contact."""

    __slots__ = ("_c1", "_c2", "_e", "_wind", "a", "dt", "p", "params", "v")

    def __init__(
        self,
        params: DynamicsParams,
        position: Vec3 = (0.0, 0.0, 0.0),
        velocity: Vec3 = (0.0, 0.0, 0.0),
    ) -> None:
        self.params = params
        self.p = [float(x) for x in position]
        self.v = [float(x) for x in velocity]
        self.a = [0.0, 0.0, 0.0]
        self.dt = params.dt
        tau, h = params.tau_s, params.dt
        self._e = math.exp(-h / tau)
        self._c1 = tau * (1.0 - self._e)
        self._c2 = tau * (h - self._c1)
        self._wind = tuple(params.wind_drag_per_s * w for w in params.wind_ned)
        if self.p[2] > 0.0:
            self.p[2] = 0.0

    @property
    def on_ground(self) -> bool:
        return self.p[2] >= ON_GROUND_Z_M

    @property
    def landed(self) -> bool:
        v = self.v
        return self.on_ground and v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < LANDED_SPEED**2

    def clip_command(self, command: Vec3) -> Vec3:
        """The command scaled down to ``|c| <= a_max`` (direction kept)."""
        cx, cy, cz = command
        norm_sq = cx * cx + cy * cy + cz * cz
        a_max = self.params.a_max
        if norm_sq > a_max * a_max:
            k = a_max / math.sqrt(norm_sq)
            return cx * k, cy * k, cz * k
        return cx, cy, cz

    def step(self, command: Vec3) -> None:
        """Advance one physics step ``dt`` with the net acceleration ``command`` held."""
        c = self.clip_command(command)
        p, v, a = self.p, self.v, self.a
        h, e, c1, c2 = self.dt, self._e, self._c1, self._c2
        airborne = p[2] < 0.0
        # Skids on the ground: no sliding unless the vehicle is lifting off.
        first_axis = 0 if airborne or c[2] < 0.0 else 2
        if first_axis:
            v[0] = v[1] = a[0] = a[1] = 0.0
        for i in range(first_axis, 3):
            d = self._wind[i] if airborne else 0.0
            ci, ai = c[i], a[i]
            p[i] += v[i] * h + (ci + d) * h * h * 0.5 + (ai - ci) * c2
            v[i] += (ci + d) * h + (ai - ci) * c1
            a[i] = ci + (ai - ci) * e
        speed_sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        v_max = self.params.v_max
        if speed_sq > v_max * v_max:
            k = v_max / math.sqrt(speed_sq)
            v[0] *= k
            v[1] *= k
            v[2] *= k
        if p[2] >= 0.0:
            p[2] = 0.0
            v[2] = min(v[2], 0.0)
            a[2] = min(a[2], 0.0)

    def run(self, command: Vec3, duration: float) -> int:
        """Step with ``command`` held for ``duration`` (whole steps); returns the step count."""
        steps = round(duration / self.dt)
        for _ in range(steps):
            self.step(command)
        return steps


def lag_response(command: float, t: float, tau: float) -> tuple[float, float, float]:
    """Analytic (position, velocity, acceleration) from rest under a constant command (one axis)."""
    e = math.exp(-t / tau)
    a = command * (1.0 - e)
    v = command * (t - tau * (1.0 - e))
    p = command * (t * t / 2.0 - tau * t + tau * tau * (1.0 - e))
    return p, v, a


class PositionNoise:
    """Seeded Gaussian noise on reported positions (telemetry only)."""

    __slots__ = ("_rng", "sigma")

    def __init__(self, sigma: float, seed: int) -> None:
        self.sigma = sigma
        self._rng = random.Random(seed)

    def sample(self) -> Vec3:
        if self.sigma <= 0.0:
            return 0.0, 0.0, 0.0
        g, s = self._rng.gauss, self.sigma
        return g(0.0, s), g(0.0, s), g(0.0, s)
