"""Per-vehicle state estimate from the fixes (no clock, no I/O: times and commands come in).

An autopilot's *reported* velocity is its estimator's, and PX4's carries a correlated error
(about 0.2 m/s RMS with a correlation time near a second, issue 12) while its position is good
to centimetres. Planned from the reported velocity as it is, the controller chases that error:
at hold it commands accelerations against a velocity that is not there (and the setpoint
mapping ``a = (u + D v) / K`` turns 0.2 m/s of error into 0.2 m/s² of command), so the vehicle
wanders. Here each axis runs a small Kalman filter over

    p' = v,   v' = K u(t - delay) - D v + b,   b' = w_b,   e' = -e / tau + w_e

with the position fix ``p`` and the reported velocity ``v + e`` as measurements: ``u`` are the
accelerations the loop commanded (acting after the uplink and the autopilot's dead time, as in
:mod:`service.control.prediction`), ``b`` a slowly varying acceleration the model does not know
(wind, drift, a gain not quite right) and ``e`` the reported velocity's own error, a
Gauss-Markov process. The velocity so trusts how the position moves over a second more than
what is reported now, and the commanded acceleration keeps it from lagging a manoeuvre.

Every fix is filtered once, at its sample time (``VehicleState.fix_time``, here in service time);
the estimate is the state *at that fix*, which the prediction then moves to when the next
setpoint acts.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from service.control.prediction import DOUBLE_INTEGRATOR, ResponseModel, command_segments

N_STATE = 4          # p, v, b, e per axis
# Fix times within this of the last one are that fix again (its age is recomputed every tick
# against a clock estimate that moves a little); fixes come 50-100 ms apart.
SAME_FIX_S = 5e-3


@dataclass(frozen=True)
class EstimatorParams:
    """Noise levels of the filter (per axis, SI units)."""

    position_sigma_m: float = 0.02          # fix noise (GPS quantisation, estimator)
    velocity_sigma: float = 0.05            # white part of the reported velocity's error
    velocity_error_sigma: float = 0.2       # its correlated part (RMS), PX4's EKF
    velocity_error_tau_s: float = 0.8       # and its correlation time
    accel_noise: float = 0.4                # white acceleration the model misses, m/s^2/sqrt(Hz)
    bias_walk: float = 0.2                  # random walk of the unknown acceleration b
    restart_after_s: float = 1.0            # a gap between fixes longer than this: start again

    def __post_init__(self) -> None:
        for name in ("position_sigma_m", "velocity_sigma", "velocity_error_sigma",
                     "velocity_error_tau_s", "accel_noise", "bias_walk", "restart_after_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"EstimatorParams.{name} must be a finite number > 0, "
                                 f"got {v!r}")


STEP_RESOLUTION_S = 1e-3   # propagation steps rounded to this: their matrices are cached
#: A response model's gain and drag (1/s) are rounded to this for the cached matrices: every
#: vehicle has its own identified model, and with the exact floats in the key 64 of them missed
#: the cache on nearly every fix (the matrices are two 8 x 8 expm; live swarm64: the filter was
#: a sixth of the service's main thread). 0.005 of gain or drag is well inside what the
#: identification resolves.
MODEL_RESOLUTION = 1e-2
_CACHE_MAX = 16384


def _discrete(h: float, params: EstimatorParams, model: ResponseModel,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """State transition, input column and process noise over ``h`` s (Van Loan)."""
    n = N_STATE
    a = np.zeros((n + 1, n + 1))       # the input u rides along as a constant fifth state
    a[0, 1] = 1.0
    a[1, 1] = -model.drag
    a[1, 2] = 1.0
    a[1, 4] = model.gain
    a[3, 3] = -1.0 / params.velocity_error_tau_s
    phi_aug = expm(a * h)
    q = np.diag([0.0, params.accel_noise ** 2, params.bias_walk ** 2,
                 2.0 * params.velocity_error_sigma ** 2 / params.velocity_error_tau_s])
    f = a[:n, :n]
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -f
    vl[:n, n:] = q
    vl[n:, n:] = f.T
    m = expm(vl * h)
    phi = m[n:, n:].T
    qd = phi @ m[:n, n:]
    return phi_aug[:n, :n], phi_aug[:n, n], 0.5 * (qd + qd.T)


class _Discretisation:
    """:func:`_discrete` by (step, model), cached: the same few steps recur every tick."""

    def __init__(self, params: EstimatorParams) -> None:
        self.params = params
        self._cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def __call__(self, h: float, model: ResponseModel,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gain = max(1, round(model.gain / MODEL_RESOLUTION))
        drag = round(model.drag / MODEL_RESOLUTION)
        key = (max(1, round(h / STEP_RESOLUTION_S)), gain, drag)
        hit = self._cache.get(key)
        if hit is None:
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            # From the key alone, so that equal keys always give equal matrices.
            rounded = replace(model, gain=gain * MODEL_RESOLUTION, drag=drag * MODEL_RESOLUTION)
            hit = _discrete(key[0] * STEP_RESOLUTION_S, self.params, rounded)
            self._cache[key] = hit
        return hit


class _Track:
    """One vehicle's filter: three axes sharing their matrices, state (4, 3)."""

    def __init__(self, t_fix: float, p: np.ndarray, v: np.ndarray,
                 params: EstimatorParams) -> None:
        self.t = t_fix
        self.x = np.zeros((N_STATE, 3))
        self.x[0], self.x[1] = p, v
        self.cov = np.diag([params.position_sigma_m ** 2,
                            params.velocity_error_sigma ** 2 + params.velocity_sigma ** 2,
                            0.5 ** 2, params.velocity_error_sigma ** 2])


class StateEstimator:
    """The fleet's filters, by vehicle."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        self.params = params or EstimatorParams()
        self._tracks: dict[int, _Track] = {}
        p = self.params
        self._h = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 1.0]])
        self._r = np.diag([p.position_sigma_m ** 2, p.velocity_sigma ** 2])
        self._discrete = _Discretisation(self.params)

    def forget(self, sysid: int) -> None:
        self._tracks.pop(sysid, None)

    def update(self, sysid: int, t_fix: float, position: ArrayLike, velocity: ArrayLike,
               commands: Iterable[tuple[float, ArrayLike]] = (),
               delay_s: float = 0.0, model: ResponseModel = DOUBLE_INTEGRATOR) -> np.ndarray:
        """The state ``[p, v]`` (6,) at ``t_fix`` after filtering the fix sampled then (the
        position as fixed: the filter's own differs by millimetres and would only add lag).

        ``commands`` are (send time, acceleration) on the clock of ``t_fix``, acting ``delay_s``
        after they were sent (uplink plus dead time). A fix seen before (same ``t_fix``) is not
        filtered again; a fix after a long gap, or older than the last one, starts the track
        again from it.
        """
        p = np.asarray(position, float).reshape(3)
        v = np.asarray(velocity, float).reshape(3)
        track = self._tracks.get(sysid)
        if (track is None or t_fix < track.t - SAME_FIX_S
                or t_fix - track.t > self.params.restart_after_s
                or not np.all(np.isfinite(track.x))):
            track = _Track(t_fix, p, v, self.params)
            self._tracks[sysid] = track
            return np.concatenate([p, track.x[1]])
        if t_fix - track.t > SAME_FIX_S:
            cmds = [(float(t), np.asarray(u, float).reshape(3)) for t, u in commands]
            for h, u in command_segments(cmds, delay_s, track.t, t_fix):
                phi, g, qd = self._discrete(h, model)
                track.x = phi @ track.x + np.outer(g, u)
                track.cov = phi @ track.cov @ phi.T + qd
            track.t = t_fix
            hm = self._h
            z = np.stack([p, v])                        # (2, 3): the measurements per axis
            s = hm @ track.cov @ hm.T + self._r
            gain = track.cov @ hm.T @ np.linalg.inv(s)
            track.x = track.x + gain @ (z - hm @ track.x)
            ikh = np.eye(N_STATE) - gain @ hm
            track.cov = ikh @ track.cov @ ikh.T + gain @ self._r @ gain.T   # Joseph form
        return np.concatenate([p, track.x[1]])
