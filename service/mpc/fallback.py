"""What to fly when a solve fails or is late: the shifted previous plan, else braking."""

from __future__ import annotations

import dataclasses

import numpy as np

from .config import Limits
from .model import double_integrator, rollout, shift_inputs
from .result import MPCResult


def _step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Exact double-integrator step of Eq. 1 for fleet states (N, 6) and inputs (N, 3)."""
    out = np.array(x, dtype=float)
    out[:, :3] += dt * x[:, 3:] + 0.5 * dt * dt * u
    out[:, 3:] += dt * u
    return out


def shifted_plan(result: MPCResult, dt: float | None = None) -> MPCResult | None:
    """The plan of ``result`` advanced by one step: inputs u[1:], last input repeated, states
    re-propagated from x[1] with the model that made the plan (``result.model``), else with the
    double integrator of Eq. 1 (time step from the result, or inferred from the plan, unless
    ``dt`` is given). None when the plan is exhausted: it has been
    shifted through its whole horizon already (``age`` + 1 >= K), so nothing of the solved plan
    would be left but the held last input.
    """
    u = np.asarray(result.u)
    x = np.asarray(result.x)
    age = int(getattr(result, "age", 0))
    if u.shape[0] <= 1 or x.shape[0] < 2 or age + 1 >= u.shape[0]:
        return None
    if dt is None:
        dt = result.dt or _infer_dt(x, u)
    new_u = shift_inputs(u)
    a, b = getattr(result, "model", None) or double_integrator(dt)
    new_x = rollout(a, b, x[1], new_u)
    if not (np.all(np.isfinite(new_u)) and np.all(np.isfinite(new_x))):
        return None
    return dataclasses.replace(result, u=new_u, x=new_x, status=f"shifted: {result.status}",
                               age=age + 1)


def _infer_dt(x: np.ndarray, u: np.ndarray) -> float:
    """dt from dv = u dt where the inputs are not negligible, else from dp = v dt + u dt^2/2."""
    dv = x[1:, :, 3:] - x[:-1, :, 3:]
    mask = np.abs(u) > 1e-6
    if np.any(mask):
        return float(np.median(dv[mask] / u[mask]))
    dp = x[1:, :, :3] - x[:-1, :, :3]
    v = x[:-1, :, 3:]
    vm = np.abs(v) > 1e-6
    if np.any(vm):
        return float(np.median(dp[vm] / v[vm]))
    return 0.1


def braking_input(x0: np.ndarray, limits: Limits, dt: float) -> np.ndarray:
    """Per-axis deceleration toward rest within +-a_max, never overshooting zero speed in one step.

    Non-finite velocities (a broken estimate) brake with zero input rather than emit NaN.
    """
    v = np.asarray(x0, dtype=float)[:, 3:6]
    if not (np.isfinite(dt) and dt > 0):
        return np.zeros_like(v)
    v = np.where(np.isfinite(v), v, 0.0)
    return np.clip(-v / dt, -limits.a_max, limits.a_max)


def braking_plan(x0: np.ndarray, limits: Limits, dt: float,
                 horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Inputs (K, N, 3) and states (K + 1, N, 6) of braking to rest over the horizon."""
    x = np.empty((horizon + 1, *np.shape(x0)))
    x[0] = np.where(np.isfinite(x0), x0, 0.0)
    u = np.empty((horizon, x.shape[1], 3))
    for s in range(horizon):
        u[s] = braking_input(x[s], limits, dt)
        x[s + 1] = _step(x[s], u[s], dt)
    return u, x
