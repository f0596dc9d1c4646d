"""Vehicle and fleet dynamics (Eq. 1) and horizon propagation.

Eq. 1 is a double integrator per axis: A = [[1, dt], [0, 1]] (x) I3, B = [[dt^2/2], [dt]] (x) I3.
(The paper prints the lower entry of B as 1, which is right only for its dt = 1; dt multiplies it
here so that any dt works.) The fleet model is I_N (x) A, I_N (x) B. Any other linear per-vehicle
model (A 6x6, B 6x3) may replace it; the state must stay [p, v] since bounds refer to it.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import ConfigError

STATE_DIM = 6
INPUT_DIM = 3


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-vehicle (A, B) of Eq. 1 for time step ``dt``."""
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ConfigError(f"dt must be a finite number > 0, got {dt!r}")
    a = np.kron(np.array([[1.0, dt], [0.0, 1.0]]), np.eye(3))
    b = np.kron(np.array([[dt * dt / 2.0], [dt]]), np.eye(3))
    return a, b


def validate_model(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Check a per-vehicle (A, B): shapes (6, 6) and (6, 3), finite; returns float copies."""
    a = np.array(a, dtype=float)
    b = np.array(b, dtype=float)
    if a.shape != (STATE_DIM, STATE_DIM):
        raise ConfigError(f"model A must be (6, 6) for the state [p, v], got shape {a.shape}")
    if b.shape != (STATE_DIM, INPUT_DIM):
        raise ConfigError(f"model B must be (6, 3) for the input [ax, ay, az], got shape {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ConfigError("model A and B must be finite")
    return a, b


def translation_invariant(a: np.ndarray) -> bool:
    """Does the model move a position only through its velocity (A's position columns
    [I; 0]: Eq. 1, or a response model with drag on the velocity)? Then a solve may be posed in
    any translated frame (one centred where the vehicles are) and give the same inputs."""
    a = np.asarray(a, dtype=float)
    return bool(np.array_equal(a[:3, :3], np.eye(3)) and not np.any(a[3:, :3]))


def fleet_matrices(n: int, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fleet model of Eq. 1: (I_N (x) A, I_N (x) B) for the stacked state (6N) and input (3N)."""
    if n < 1:
        raise ConfigError(f"the fleet needs at least one vehicle, got n = {n}")
    a, b = validate_model(a, b)
    return np.kron(np.eye(n), a), np.kron(np.eye(n), b)


def rollout(a: np.ndarray, b: np.ndarray, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """States (S + 1, N, 6) of the per-vehicle model x+ = A x + B u from ``x0`` (N, 6) under
    inputs ``u`` (S, N, 3); row 0 is x0. The one roll-out of the core: plans, warm starts,
    checks and shifted fallback plans all predict with it, so any (A, B) is honoured alike."""
    x = np.empty((u.shape[0] + 1, *np.shape(x0)))
    x[0] = x0
    at, bt = a.T, b.T
    for s in range(u.shape[0]):
        x[s + 1] = x[s] @ at + u[s] @ bt
    return x


def shift_inputs(u: np.ndarray) -> np.ndarray:
    """The input sequence (S, ...) advanced one step: u[1:], the last input held once more."""
    return np.concatenate([u[1:], u[-1:]], axis=0)
