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

Given a ``response`` (``response.ResponseModel``: PX4's or ArduCopter's measured behaviour) the
command instead passes that model's jerk limit, dead time, gain and lag, and the net acceleration
is ``y - drag v + drift + wind``; the lag output is averaged over the step and the drag is
integrated exactly, so the state is exact to O(dt^2) in the lag only.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from .response import AxisFilter, Drift, ResponseModel, drag_step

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
    """3D point mass with first-order acceleration tracking, limits and ground contact.

    With ``response`` set it flies that autopilot response model instead (``seed`` picks the
    phase and turning sense of its drift).
    """

    __slots__ = (
        "_c1",
        "_c2",
        "_drag",
        "_drag_e",
        "_drift",
        "_e",
        "_filters",
        "_own",
        "_wind",
        "a",
        "dt",
        "p",
        "params",
        "response",
        "thrust",
        "v",
    )

    def __init__(
        self,
        params: DynamicsParams,
        position: Vec3 = (0.0, 0.0, 0.0),
        velocity: Vec3 = (0.0, 0.0, 0.0),
        response: ResponseModel | None = None,
        seed: int = 0,
    ) -> None:
        self.params = params
        self.response = response
        self.p = [float(x) for x in position]
        self.v = [float(x) for x in velocity]
        self.a = [0.0, 0.0, 0.0]
        self.dt = params.dt
        tau, h = params.tau_s, params.dt
        self._e = math.exp(-h / tau)
        self._c1 = tau * (1.0 - self._e)
        self._c2 = tau * (h - self._c1)
        self._wind = tuple(params.wind_drag_per_s * w for w in params.wind_ned)
        self._filters: tuple[AxisFilter, ...] = ()
        self._own = [0.0, 0.0, 0.0]
        # Acceleration the rotors produce (what tilts the vehicle): the lag output, before drag,
        # drift and wind; the same list as ``a`` for the ideal vehicle.
        self.thrust = self.a if response is None else [0.0, 0.0, 0.0]
        self._drag = (0.0, 0.0, 0.0)
        self._drag_e = (1.0, 1.0, 1.0)
        self._drift: Drift | None = None
        if response is not None:
            h = params.dt
            self._filters = tuple(AxisFilter(response.axis(i), h) for i in range(3))
            self._drag = tuple(response.axis(i).drag_per_s for i in range(3))
            self._drag_e = tuple(math.exp(-d * h) for d in self._drag)
            if response.drift_accel > 0.0:
                rng = random.Random(seed)
                period = response.drift_period_s * rng.choice((-1.0, 1.0))
                self._drift = Drift(
                    response.drift_accel, period, rng.uniform(0.0, 2.0 * math.pi), h
                )
        if self.p[2] > 0.0:
            self.p[2] = 0.0

    def drag(self, axis: int) -> float:
        """Linear drag (1/s) of ``axis``: what an autopilot's own closed loops compensate."""
        return self._drag[axis]

    def gain(self, axis: int) -> float:
        return self._filters[axis].gain if self._filters else 1.0

    @property
    def on_ground(self) -> bool:
        return self.p[2] >= ON_GROUND_Z_M

    @property
    def landed(self) -> bool:
        v = self.v
        return self.on_ground and v[0] * v[0] + v[1] * v[1] + v[2] * v[2] < LANDED_SPEED**2

    def _clip_scale(self, command: Vec3) -> float:
        cx, cy, cz = command
        norm_sq = cx * cx + cy * cy + cz * cz
        a_max = self.params.a_max
        return a_max / math.sqrt(norm_sq) if norm_sq > a_max * a_max else 1.0

    def clip_command(self, command: Vec3) -> Vec3:
        """The command scaled down to ``|c| <= a_max`` (direction kept)."""
        cx, cy, cz = command
        k = self._clip_scale(command)
        if k != 1.0:
            return cx * k, cy * k, cz * k
        return cx, cy, cz

    def step(self, command: Vec3, open_loop: Vec3 | None = None) -> None:
        """Advance one physics step ``dt`` with the net acceleration ``command`` held.

        ``open_loop`` is the part of the command that is a GCS acceleration setpoint: with a
        response model it goes through that model, while ``command`` (the autopilot's own
        closed loops, already compensating drag) goes through the plain lag ``tau_s``.
        """
        if open_loop is not None:
            command = (
                command[0] + open_loop[0],
                command[1] + open_loop[1],
                command[2] + open_loop[2],
            )
        if self._filters:
            # The a_max clip scales both parts alike.
            k = self._clip_scale(command)
            ext = (0.0, 0.0, 0.0) if open_loop is None else open_loop
            c = (command[0] * k, command[1] * k, command[2] * k)
            e = (ext[0] * k, ext[1] * k, ext[2] * k)
            self._step_response((c[0] - e[0], c[1] - e[1], c[2] - e[2]), e, c)
            return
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
        self._bound()

    def _bound(self) -> bool:
        """Cap the speed at v_max and keep the vehicle on or above the ground (NED: z <= 0, no
        downward speed or acceleration on it); True when it is on the ground."""
        p, v, a = self.p, self.v, self.a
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
            return True
        return False

    def _step_response(self, own: Vec3, ext: Vec3, c: Vec3) -> None:
        p, v, a, filters, y_own = self.p, self.v, self.a, self._filters, self.thrust
        h, e = self.dt, self._e
        airborne = p[2] < 0.0
        first_axis = 0 if airborne or c[2] < 0.0 else 2
        if first_axis:
            v[0] = v[1] = a[0] = a[1] = 0.0
            self._own[0] = self._own[1] = 0.0
            filters[0].reset()
            filters[1].reset()
        bx, by = self._drift.step() if self._drift is not None and airborne else (0.0, 0.0)
        bias = (bx, by, 0.0)
        for i in range(first_axis, 3):
            # The autopilot's own loops: the plain lag; the GCS setpoint: the response model.
            o0 = self._own[i]
            o1 = own[i] + (o0 - own[i]) * e
            self._own[i] = o1
            f = filters[i].step(ext[i]) + 0.5 * (o0 + o1) + bias[i]
            f += self._wind[i] if airborne else 0.0
            v0 = v[i]
            drag = self._drag[i]
            v1 = drag_step(v0, f, drag, self._drag_e[i], h)
            p[i] += 0.5 * (v0 + v1) * h
            v[i] = v1
            y_own[i] = filters[i].y + o1
            a[i] = y_own[i] + bias[i] - drag * v1
        # _bound() first: it must run every step, the ground check only short-circuits after it.
        if self._bound() and v[2] == 0.0 and c[2] >= 0.0:
            filters[2].reset()
            self._own[2] = 0.0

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


class VelocityNoise:
    """Seeded Gauss-Markov error on reported velocities (an estimator's, correlated in time).

    Per axis ``n(t + h) = n e^(-h / tau) + sigma sqrt(1 - e^(-2 h / tau)) g``: stationary RMS
    ``sigma`` whatever the sampling times, which are the telemetry instants (simulated time).
    """

    __slots__ = ("_n", "_rng", "_t", "sigma", "tau")

    def __init__(self, sigma: float, tau: float, seed: int) -> None:
        self.sigma, self.tau = sigma, tau
        self._rng = random.Random(seed)
        self._t: float | None = None
        self._n = (0.0, 0.0, 0.0)

    def sample(self, t: float) -> Vec3:
        if self.sigma <= 0.0:
            return 0.0, 0.0, 0.0
        if self._t is None:
            g, s = self._rng.gauss, self.sigma
            self._n = (g(0.0, s), g(0.0, s), g(0.0, s))
        elif t > self._t:
            e = math.exp(-(t - self._t) / self.tau)
            k = self.sigma * math.sqrt(1.0 - e * e)
            g = self._rng.gauss
            n = self._n
            self._n = (
                n[0] * e + k * g(0.0, 1.0),
                n[1] * e + k * g(0.0, 1.0),
                n[2] * e + k * g(0.0, 1.0),
            )
        else:
            return self._n
        self._t = t
        return self._n
