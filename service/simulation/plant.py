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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Plant", "PlantConfig", "Trajectory"]


@dataclass(frozen=True)
class PlantConfig:
    actuator_tau: float = 0.0  # first-order acceleration lag time constant, s (0 = ideal)
    position_noise: float = 0.0  # measurement noise std, m
    velocity_noise: float = 0.0  # measurement noise std, m/s
    substeps: int = 10  # integration sub-steps per control tick

    def __post_init__(self) -> None:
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

    def positions_at(self, k: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Positions (len(k), len(s), N, 3) in segments ``k`` at fractions ``s`` (0..1) of them."""
        h = (self.t[k + 1] - self.t[k])[:, None, None, None]
        tau = h * np.asarray(s, dtype=float)[None, :, None, None]
        p = self.x[k, :, :3][:, None]
        v = self.x[k, :, 3:][:, None]
        a = self.a[k][:, None]
        return p + v * tau + 0.5 * a * tau * tau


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
        self._t = [0.0]
        self._x = [x0.copy()]
        self._a: list[np.ndarray] = []

    def measure(self) -> np.ndarray:
        """The state as the controller sees it (true state plus measurement noise)."""
        c = self.config
        if c.position_noise == 0.0 and c.velocity_noise == 0.0:
            return self.x.copy()
        noise = self._rng.standard_normal(self.x.shape)
        noise[:, :3] *= c.position_noise
        noise[:, 3:] *= c.velocity_noise
        return self.x + noise

    def step(self, u: np.ndarray) -> np.ndarray:
        """Hold command ``u`` (N, 3) for one tick; returns the new true state (N, 6)."""
        u = np.asarray(u, dtype=float)
        if u.shape != self.accel.shape or not np.all(np.isfinite(u)):
            raise ValueError(f"input must be finite with shape {self.accel.shape}, got {u!r}")
        n_sub = self.config.substeps
        h = self.dt / n_sub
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
