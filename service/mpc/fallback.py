"""What to fly when a solve fails or is late: the shifted previous plan, braking along its
path (a common time scaling of one solve's plan, safe for every pair by construction), else
per-axis braking."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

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
    would be left but the held last input. A :class:`BrakingPlan` is advanced along its stored
    path points instead and never runs out (it ends at rest).
    """
    if isinstance(result, BrakingPlan):
        return _advance_braking(result)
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


# ---- braking along the last good plan's path -------------------------------------------------
#
# Per-axis braking (``braking_input``) is not safe by construction: two vehicles flying toward
# each other on a plan that swerves both brake straight along their current velocities and may
# still meet. A common time scaling of one solve's plan is: every vehicle is flown at the
# position its plan has at the *same* plan time tau(t), with tau' = sigma(t) decreasing from 1
# to 0, so at every instant the fleet's positions are the plan's positions at one plan time and
# every pair is exactly as far apart as the plan (checked by the solve) had them then. Once
# sigma = 0 the fleet holds the plan's positions at the final tau: still one plan instant. A
# per-vehicle scaling would not do: vehicle i at tau_i and j at tau_j != tau_i are at plan
# points the solve never compared. tau stays within the plan's own (solved) steps, so nothing
# flown is an extrapolation. See docs/service.md, "When solves fail".


@dataclass(frozen=True)
class BrakingPlan(MPCResult):
    """A plan that flies the path of a solved one under a common time scaling down to rest
    (``path_braking_plan``), then holds its stopping point. Its states are the path's own
    points (not a roll-out), so it is advanced by dropping its first step
    (``shifted_plan``), and it never runs out: its tail is the stopping point at rest."""

    #: The step of this plan from which it is at rest at its stopping point (0: holding it).
    stop_step: int = 0
    #: The deceleration the time scaling adds to the plan's own accelerations, at most (per
    #: axis, m/s^2): the path's speed times the rate's fall per second.
    decel_m_s2: float = 0.0


def path_point(x: np.ndarray, tau: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) and velocities (N, 3, m/s of plan time) of the plan states ``x``
    (S + 1, N, 6) at plan time ``tau`` (in steps of ``dt``, clipped to 0..S), by cubic Hermite
    interpolation of the samples' positions and velocities: exact for the double integrator's
    constant-input pieces (quadratics), and the samples themselves at whole steps."""
    last = x.shape[0] - 1
    if last < 1:
        return np.array(x[0, :, :3]), np.array(x[0, :, 3:6])
    tau = min(max(float(tau), 0.0), float(last))
    s = min(int(np.floor(tau)), last - 1)
    w = tau - s
    p0, v0 = x[s, :, :3], x[s, :, 3:6]
    p1, v1 = x[s + 1, :, :3], x[s + 1, :, 3:6]
    w2, w3 = w * w, w * w * w
    pos = ((2 * w3 - 3 * w2 + 1) * p0 + (w3 - 2 * w2 + w) * dt * v0
           + (-2 * w3 + 3 * w2) * p1 + (w3 - w2) * dt * v1)
    vel = ((6 * w2 - 6 * w) * p0 / dt + (3 * w2 - 4 * w + 1) * v0
           + (-6 * w2 + 6 * w) * p1 / dt + (3 * w2 - 2 * w) * v1)
    return np.asarray(pos), np.asarray(vel)


def path_braking_plan(plan: MPCResult, *, start: int = 1, solved_steps: int | None = None,
                      dt: float | None = None) -> BrakingPlan | None:
    """Brake along ``plan``'s path from its step ``start`` (this tick: 1 for the plan flown
    last tick) to rest: a common time scaling whose rate sigma falls linearly from 1 to 0 over
    J ticks, J as long as the horizon allows (at most K ticks, the plan's length, and at most
    twice the solved steps left, since braking covers J / 2 steps of plan time), then the
    stopping point held. ``solved_steps``: the last step of ``plan`` that its solve checked
    (K - age for a plan shifted ``age`` times; default K - age). None when no solved step is
    left beyond ``start`` or the plan is not finite.

    The inputs are the feed-forward accelerations between the braking states ((v_{j+1} - v_j)
    / dt): the plan's own, scaled by sigma^2, plus the deceleration of the scaling
    (``decel_m_s2``); they may exceed the acceleration box when braking starts late."""
    u = np.asarray(plan.u, float)
    x = np.asarray(plan.x, float)
    if u.ndim != 3 or x.ndim != 3 or x.shape[0] != u.shape[0] + 1:
        return None
    k, n = u.shape[0], u.shape[1]
    age = int(getattr(plan, "age", 0))
    solved = min(k - age if solved_steps is None else int(solved_steps), k)
    left = solved - start
    if left <= 0 or not (np.all(np.isfinite(u)) and np.all(np.isfinite(x))):
        return None
    if dt is None:
        dt = plan.dt or _infer_dt(x, u)
    ticks = max(1, min(k, int(np.floor(2 * left))))
    xb = np.empty((k + 1, n, 6))
    speed = 0.0
    for j in range(k + 1):
        jj = min(j, ticks)
        sigma = 1.0 - jj / ticks
        tau = start + jj - jj * jj / (2.0 * ticks)      # integral of the linear rate
        pos, vel = path_point(x, tau, dt)
        xb[j, :, :3] = pos
        xb[j, :, 3:] = vel * sigma
        if jj < ticks:
            speed = max(speed, float(np.max(np.abs(vel), initial=0.0)))
    ub = np.diff(xb[:, :, 3:], axis=0) / dt
    if not (np.all(np.isfinite(xb)) and np.all(np.isfinite(ub))):
        return None
    base = {f.name: getattr(plan, f.name) for f in dataclasses.fields(MPCResult)}
    base.update(u=ub, x=xb, success=False, model=None, dt=dt, braked=(),
                status=f"braking along the path of the plan solved {age} step(s) ago",
                age=age + start)
    return BrakingPlan(**base, stop_step=ticks, decel_m_s2=speed / (ticks * dt))


def _advance_braking(plan: BrakingPlan) -> BrakingPlan:
    """One step on along a braking plan: its states are the path's points, so they are taken
    as they are (no roll-out); the stopping point at rest is repeated at the end."""
    x = np.asarray(plan.x, float)
    u = np.asarray(plan.u, float)
    rest = x[-1:].copy()
    rest[:, :, 3:] = 0.0
    new_x = np.concatenate([x[1:], rest], axis=0)
    new_u = np.concatenate([u[1:], np.zeros_like(u[-1:])], axis=0)
    return dataclasses.replace(plan, u=new_u, x=new_x, age=plan.age + 1,
                               stop_step=max(0, plan.stop_step - 1))
