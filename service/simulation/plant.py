"""The simulated fleet: the MPC's double integrator (paper Eq. 1) integrated between control ticks.

Each tick the commanded acceleration ``u`` is held for ``dt`` and the plant is integrated in
``substeps`` equal sub-intervals. With ``actuator_tau > 0`` the achieved acceleration follows the
command through a first-order lag, discretised exactly at the sub-step boundaries and held
constant within each sub-step. Within a sub-step the acceleration is therefore constant and the
position is an exact quadratic in time: the recorded :class:`Trajectory` *is* the continuous-time
trajectory (no interpolation error), which the metrics use to check separation and clearance
between the samples.

Noise (``position_noise``, ``velocity_noise``, standard deviations in m and m/s) is measurement
noise: it corrupts the state handed to the controller, never the true trajectory, and comes from a
generator seeded by the scenario so runs are reproducible.

``response`` picks how the vehicles answer the command: ``"lag"`` (default) is the lag above;
``"px4"``, ``"ardupilot"``, ``"ideal"`` or a ``key=value,...`` spec fly the stub's measured
autopilot response models (``sim_sitl_stub.response``: PX4 open loop against drag with dead time,
hold drift and a correlated error on the measured velocity; ArduCopter jerk-limited with dead time
and overshoot). Then each sub-step's recorded acceleration is the mean over it, so the recorded
quadratic pieces join the states exactly at the sub-step boundaries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_sitl_stub.errors import StubConfigError
from sim_sitl_stub.response import AxisFilter, Drift, ResponseModel, drag_step, parse_response

__all__ = ["Plant", "PlantConfig", "Trajectory"]


@dataclass(frozen=True)
class PlantConfig:
    actuator_tau: float = 0.0  # first-order acceleration lag time constant, s (0 = ideal)
    position_noise: float = 0.0  # measurement noise std, m
    velocity_noise: float = 0.0  # measurement noise std, m/s
    substeps: int = 10  # integration sub-steps per control tick
    response: str = "lag"  # lag (actuator_tau) | px4 | ardupilot | ideal | key=value,... spec

    def response_model(self) -> ResponseModel | None:
        """The autopilot response model flown, None for the plain ``actuator_tau`` lag."""
        if self.response == "lag":
            return None
        try:
            return parse_response(self.response)
        except StubConfigError as err:
            raise ValueError(f"PlantConfig.response={self.response!r}: {err}") from None

    def __post_init__(self) -> None:
        if not isinstance(self.response, str):
            raise ValueError(f"PlantConfig.response must be a string, got {self.response!r}")
        self.response_model()
        for name in ("actuator_tau", "position_noise", "velocity_noise"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"PlantConfig.{name} must be finite and >= 0, got {value!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"PlantConfig.substeps must be an integer >= 1, got {self.substeps!r}")


@dataclass(frozen=True)
class Trajectory:
    """Piecewise-quadratic fleet trajectory: constant acceleration on each segment.

    ``t`` (S + 1,) segment boundaries, ``x`` (S + 1, N, 6) states at the boundaries, ``a`` (S, N, 3)
    the acceleration held on each segment. Position inside segment k at ``t[k] + s`` is
    ``p + v s + a s^2 / 2``.
    """

    t: np.ndarray
    x: np.ndarray
    a: np.ndarray


def _propagate(x: np.ndarray, a: np.ndarray, h: float) -> np.ndarray:
    p, v = x[:, :3], x[:, 3:]
    return np.concatenate([p + v * h + 0.5 * a * h * h, v + a * h], axis=1)


class Plant:
    """True fleet state, advanced one control tick at a time."""

    def __init__(self, config: PlantConfig, initial_states: np.ndarray, dt: float, seed: int = 0):
        x0 = np.asarray(initial_states, dtype=float)
        if x0.ndim != 2 or x0.shape[1] != 6:
            raise ValueError(f"initial_states must have shape (N, 6), got {x0.shape}")
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.config = config
        self.dt = float(dt)
        self.t = 0.0
        self.x = x0.copy()
        self.accel = np.zeros((x0.shape[0], 3))  # achieved acceleration (lag state)
        self._rng = np.random.default_rng(seed)
        self._response = _ResponsePlant.build(config, x0.shape[0], self.dt, seed)
        self._t = [0.0]
        self._x = [x0.copy()]
        self._a: list[np.ndarray] = []

    def measure(self) -> np.ndarray:
        """The state as the controller sees it (true state plus measurement noise)."""
        c = self.config
        x = self.x.copy()
        if self._response is not None:
            x[:, 3:] += self._response.velocity_error
        if c.position_noise == 0.0 and c.velocity_noise == 0.0:
            return x
        noise = self._rng.standard_normal(self.x.shape)
        noise[:, :3] *= c.position_noise
        noise[:, 3:] *= c.velocity_noise
        return x + noise

    def step(self, u: np.ndarray) -> np.ndarray:
        """Hold command ``u`` (N, 3) for one tick; returns the new true state (N, 6)."""
        u = np.asarray(u, dtype=float)
        if u.shape != self.accel.shape or not np.all(np.isfinite(u)):
            raise ValueError(f"input must be finite with shape {self.accel.shape}, got {u!r}")
        n_sub = self.config.substeps
        h = self.dt / n_sub
        if self._response is not None:
            for i in range(n_sub):
                self.x, self.accel = self._response.step(self.x, u)
                self._a.append(self.accel.copy())
                self._x.append(self.x.copy())
                self._t.append(self.t + (i + 1) * h)
            self._response.advance_noise(self.dt)
            self.t += self.dt
            self._t[-1] = self.t
            return self.x.copy()
        tau = self.config.actuator_tau
        alpha = 1.0 if tau == 0.0 else 1.0 - np.exp(-h / tau)
        for i in range(n_sub):
            self.accel = self.accel + alpha * (u - self.accel)
            self.x = _propagate(self.x, self.accel, h)
            self._a.append(self.accel.copy())
            self._x.append(self.x.copy())
            self._t.append(self.t + (i + 1) * h)
        self.t += self.dt
        self._t[-1] = self.t  # no drift of the tick instants from summing sub-steps
        return self.x.copy()

    def trajectory(self) -> Trajectory:
        n = self.x.shape[0]
        a = np.array(self._a) if self._a else np.zeros((0, n, 3))
        return Trajectory(t=np.array(self._t), x=np.array(self._x), a=a)


class _ResponsePlant:
    """Per vehicle and axis the stub's response filters (plain floats, like the stub itself)."""

    def __init__(self, model: ResponseModel, n: int, h: float, seed: int) -> None:
        self.h = h
        self.filters = [[AxisFilter(model.axis(i), h) for i in range(3)] for _ in range(n)]
        self.drag = [model.axis(i).drag_per_s for i in range(3)]
        self.drag_e = [math.exp(-d * h) for d in self.drag]
        rng = np.random.default_rng(seed + 7919)
        self.drifts = [
            Drift(model.drift_accel, model.drift_period_s * float(rng.choice((-1.0, 1.0))),
                  float(rng.uniform(0.0, 2.0 * math.pi)), h)
            for _ in range(n)
        ] if model.drift_accel > 0.0 else []
        self.noise_rms = model.velocity_noise
        self.noise_tau = model.velocity_noise_tau_s
        self._rng = rng
        self.velocity_error = (rng.standard_normal((n, 3)) * self.noise_rms
                               if self.noise_rms > 0.0 else np.zeros((n, 3)))

    @classmethod
    def build(cls, config: PlantConfig, n: int, dt: float, seed: int) -> _ResponsePlant | None:
        model = config.response_model()
        return None if model is None else cls(model, n, dt / config.substeps, seed)

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One sub-step: new states and the mean acceleration over it."""
        h = self.h
        out = x.copy()
        accel = np.zeros((x.shape[0], 3))
        for k, filters in enumerate(self.filters):
            bias = self.drifts[k].step() if self.drifts else (0.0, 0.0)
            for i in range(3):
                f = filters[i].step(float(u[k, i])) + (bias[i] if i < 2 else 0.0)
                v0 = float(x[k, 3 + i])
                v1 = drag_step(v0, f, self.drag[i], self.drag_e[i], h)
                out[k, i] = x[k, i] + 0.5 * (v0 + v1) * h
                out[k, 3 + i] = v1
                accel[k, i] = (v1 - v0) / h
        return out, accel

    def advance_noise(self, dt: float) -> None:
        """The velocity-estimate error (Gauss-Markov) moves on by one control tick."""
        if self.noise_rms <= 0.0:
            return
        e = math.exp(-dt / self.noise_tau)
        shocks = self._rng.standard_normal(self.velocity_error.shape)
        kick = self.noise_rms * math.sqrt(1.0 - e * e)
        self.velocity_error = self.velocity_error * e + kick * shocks
