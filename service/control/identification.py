"""Each vehicle's response to acceleration setpoints, identified in flight (pure: no I/O, no clock).

Per axis the model is the one measured on real autopilots (docs/vehicle-model.md)::

    u --jerk limit J--> --dead time L--> --lag tau--> w ;   dv/dt = K w - D v + b

From the commands the loop sent (held for a tick each) and the velocities in its snapshots,
``AxisFit`` fits it over a sliding window of contiguous commanded ticks: a grid over the
nonlinear parameters (J, tau, L) on a fine time grid (a tenth of a tick) and, for each grid
point, linear least squares for K, D and the bias b on the velocity increments
``v[k+1] - v[k] = K int(w) - D int(v) + b dt``; the grid point with the smallest residual wins.
An axis only takes a fit that is *excited* (the command varied, the parameter standard errors
are small, the fit explains the motion) and inside the bounds; until then it keeps the
per-autopilot default from the measured table (``DEFAULTS``) and says ``identified: false``.

``VehicleModels`` keeps one identifier per vehicle, is fed once per tick by the control loop
(``observe``), fits at most one vehicle per tick (a few ms), and maps a planned acceleration to
the setpoint that makes the vehicle fly it (``command``: ``(a_plan + D v) / K``, inverting gain
and drag; the dead time is exposed, ``dead_time_s``, for the delay compensation).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.signal import lfilter

AXES = ("north", "east", "down")
FINE = 10                       # fine steps per tick for the filters
WINDOW_TICKS = 120              # samples in a fit window (12 s at 10 Hz)
MIN_TICKS = 60                  # ... and at least this many contiguous ones
FIT_EVERY_TICKS = 20            # a vehicle is refitted at most this often
BURN_IN_TICKS = 10              # residuals skipped while the filters forget their start state
MIN_COMMAND_STD = 0.12          # m/s²: less command variation than this is no excitation
MAX_GAIN_SE = 0.08              # relative standard error of K to accept a fit
MAX_DRAG_SE = 0.15              # 1/s standard error of D to accept a fit
MIN_R2 = 0.6
NO_JERK_LIMIT = 15.0            # m/s³: a fitted limit at or above this is "none"
JERK_GRID = (3.0, 4.0, 5.0, 5.5, 6.0, 7.0, 9.0, math.inf)
TAU_GRID = (0.02, 0.03, 0.04, 0.05, 0.07, 0.1, 0.15, 0.2)
MAX_DEAD_TIME_S = 0.25
BOUNDS = {"gain": (0.5, 2.0), "drag_per_s": (0.0, 3.0)}
MAX_GAP_TICKS = 2.5             # a longer interval between two samples restarts the window
BLEND = 0.5                     # weight of a new fit once an axis is identified


@dataclass(frozen=True)
class AxisModel:
    """One axis of a vehicle's response (``jerk_max`` None: no jerk limit)."""

    gain: float
    drag_per_s: float
    dead_time_s: float
    tau_s: float
    jerk_max: float | None
    identified: bool = False
    r2: float | None = None
    fits: int = 0

    def to_json(self) -> dict[str, Any]:
        return {"gain": round(self.gain, 4), "drag_per_s": round(self.drag_per_s, 4),
                "dead_time_s": round(self.dead_time_s, 4), "tau_s": round(self.tau_s, 4),
                "jerk_max": None if self.jerk_max is None else round(self.jerk_max, 3),
                "identified": self.identified,
                "fit_r2": None if self.r2 is None else round(self.r2, 4), "fits": self.fits}


def _axes(h: AxisModel, v: AxisModel) -> tuple[AxisModel, AxisModel, AxisModel]:
    return h, h, v


# The measured table (docs/vehicle-model.md): what each autopilot flies until identified.
DEFAULTS: dict[str, tuple[AxisModel, AxisModel, AxisModel]] = {
    "px4": _axes(AxisModel(1.0, 1.0, 0.1, 0.07, None), AxisModel(1.0, 1.0, 0.02, 0.04, None)),
    "ardupilot": _axes(AxisModel(1.05, 0.0, 0.07, 0.05, 5.0),
                       AxisModel(1.05, 0.0, 0.07, 0.05, 5.0)),
    "unknown": _axes(AxisModel(1.0, 0.0, 0.0, 0.15, None), AxisModel(1.0, 0.0, 0.0, 0.15, None)),
}


@dataclass(frozen=True)
class VehicleModel:
    autopilot: str
    axes: tuple[AxisModel, AxisModel, AxisModel]

    @property
    def identified(self) -> bool:
        """The horizontal axes are identified (the vertical one is rarely excited)."""
        return self.axes[0].identified and self.axes[1].identified

    def to_json(self) -> dict[str, Any]:
        return {"autopilot": self.autopilot, "identified": self.identified,
                "axes": {name: ax.to_json() for name, ax in zip(AXES, self.axes, strict=True)}}


@dataclass(frozen=True)
class AxisFitResult:
    gain: float
    drag_per_s: float
    bias: float
    dead_time_s: float
    tau_s: float
    jerk_max: float
    r2: float
    gain_se: float
    drag_se: float


def _jerk_limited(u: np.ndarray, jerk_steps: np.ndarray) -> np.ndarray:
    """(len(jerk_steps), n): ``u`` (n,) through rate limits of ``jerk_steps`` per sample."""
    out = np.empty((jerk_steps.size, u.size))
    s = np.full(jerk_steps.size, u[0])
    for n, x in enumerate(u):
        s = s + np.minimum(np.maximum(x - s, -jerk_steps), jerk_steps)
        out[:, n] = s
    return out


def fit_axis(u: np.ndarray, v: np.ndarray, dt: float,
             t: np.ndarray | None = None) -> AxisFitResult | None:
    """Fit one axis from ``u`` (m, command held from sample k to k + 1) and ``v`` (m + 1,
    velocity at sample k), sampled at ``t`` (m + 1; default every ``dt``: the real ticks jitter,
    and each command is held until the next one went out).

    None when the window carries too little excitation (the command barely varied).
    """
    m = u.size
    if m < MIN_TICKS or v.size != m + 1 or not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
        return None
    if float(np.std(u)) < MIN_COMMAND_STD:
        return None
    h = dt / FINE
    t = np.arange(m + 1) * dt if t is None else np.asarray(t, dtype=float)
    idx = np.round((t - t[0]) / h).astype(int)                       # fine index of sample k
    if np.any(np.diff(idx) < 1):
        return None
    u_fine = np.repeat(u, np.diff(idx))
    jerks = np.array(JERK_GRID)
    shaped = _jerk_limited(u_fine, jerks * h)                        # (J, n)
    taus = np.array(TAU_GRID)
    e = np.exp(-h / taus)                                            # (T,)
    lagged = np.empty((taus.size, jerks.size, u_fine.size))
    for i, ei in enumerate(e):
        # Exact zero-order hold on the fine grid: y[n+1] = e y[n] + (1 - e) x[n], from rest on
        # the first input; integrated over a fine step as the mean of its two ends.
        ends, _ = lfilter([1.0 - ei], [1.0, -ei], shaped, axis=1, zi=ei * shaped[:, :1])
        lagged[i, :, 0] = 0.5 * (shaped[:, 0] + ends[:, 0])
        lagged[i, :, 1:] = 0.5 * (ends[:, :-1] + ends[:, 1:])
    cum = np.concatenate([np.zeros((taus.size, jerks.size, 1)), np.cumsum(lagged, axis=2) * h],
                         axis=2)                                     # integral from the start
    delays = np.arange(0, round(MAX_DEAD_TIME_S / h) + 1)
    k0 = BURN_IN_TICKS
    ks = np.arange(k0, m)
    y_target = v[k0 + 1:] - v[k0:-1]                                 # (S,)
    spans = (idx[k0 + 1:] - idx[k0:-1]) * h                          # sample intervals, s
    v_int = 0.5 * (v[k0 + 1:] + v[k0:-1]) * spans
    # int over interval k of w(t - L): cum[idx[k + 1] - d] - cum[idx[k] - d]; before the window
    # the command is taken as its first value (the filters' start state).
    hi = idx[ks + 1][None, :] - delays[:, None]                      # (D, S)
    lo = idx[ks][None, :] - delays[:, None]
    first = u[0]
    w_int = (cum[:, :, np.clip(hi, 0, None)] - cum[:, :, np.clip(lo, 0, None)]
             + first * h * (np.clip(-lo, 0, None) - np.clip(-hi, 0, None))[None, None])
    # Batched least squares y = K w_int - D v_int + b span over every (tau, J, delay): only the
    # first regressor depends on the grid point, so the normal equations are matrix-vector work.
    x1 = w_int.reshape(-1, ks.size)                                  # (G, S)
    x2 = -v_int
    n_s = ks.size
    g = x1.shape[0]
    gram = np.empty((g, 3, 3))
    gram[:, 0, 0] = np.einsum("gs,gs->g", x1, x1)
    gram[:, 0, 1] = gram[:, 1, 0] = x1 @ x2
    gram[:, 0, 2] = gram[:, 2, 0] = x1 @ spans
    gram[:, 1, 1] = x2 @ x2
    gram[:, 1, 2] = gram[:, 2, 1] = x2 @ spans
    gram[:, 2, 2] = spans @ spans
    gram += 1e-12 * np.eye(3)
    rhs = np.empty((g, 3))
    rhs[:, 0] = x1 @ y_target
    rhs[:, 1] = x2 @ y_target
    rhs[:, 2] = spans @ y_target
    try:
        theta = np.linalg.solve(gram, rhs[..., None])[..., 0]       # (G, 3)
    except np.linalg.LinAlgError:
        return None             # degenerate window (e.g. a velocity that never changed)
    sse = np.maximum(float(y_target @ y_target) - np.einsum("gi,gi->g", theta, rhs), 0.0)
    best = int(np.argmin(sse))
    sst = float(np.sum((y_target - y_target.mean()) ** 2))
    if not sst > 0.0 or not np.all(np.isfinite(theta[best])):
        return None
    dof = max(1, n_s - 3)
    sigma2 = float(sse[best]) / dof
    try:
        cov = sigma2 * np.linalg.inv(gram[best])
    except np.linalg.LinAlgError:
        return None
    i_tau, i_j, i_d = np.unravel_index(best, (taus.size, jerks.size, delays.size))
    gain, drag, bias = (float(x) for x in theta[best])
    return AxisFitResult(gain=gain, drag_per_s=drag, bias=bias,
                         dead_time_s=float(delays[i_d] * h), tau_s=float(taus[i_tau]),
                         jerk_max=float(jerks[i_j]), r2=1.0 - float(sse[best]) / sst,
                         gain_se=math.sqrt(max(0.0, float(cov[0, 0]))),
                         drag_se=math.sqrt(max(0.0, float(cov[1, 1]))))


def accept(fit: AxisFitResult | None) -> bool:
    """Excited, well determined, explaining the motion and inside the bounds."""
    if fit is None or fit.r2 < MIN_R2:
        return False
    lo, hi = BOUNDS["gain"]
    if not lo <= fit.gain <= hi or fit.gain_se > MAX_GAIN_SE * fit.gain:
        return False
    lo, hi = BOUNDS["drag_per_s"]
    return lo - 0.1 <= fit.drag_per_s <= hi and fit.drag_se <= MAX_DRAG_SE


def updated(axis: AxisModel, fit: AxisFitResult) -> AxisModel:
    """The axis after an accepted fit (blended with what was identified before)."""
    jerk = None if fit.jerk_max >= NO_JERK_LIMIT else fit.jerk_max
    drag = min(max(fit.drag_per_s, 0.0), BOUNDS["drag_per_s"][1])
    new = AxisModel(fit.gain, drag, fit.dead_time_s, fit.tau_s, jerk, True, fit.r2,
                    axis.fits + 1)
    if not axis.identified:
        return new
    w = BLEND

    def mix(a: float, b: float) -> float:
        return (1.0 - w) * a + w * b

    mixed_jerk = jerk if jerk is None or axis.jerk_max is None else mix(axis.jerk_max, jerk)
    return replace(new, gain=mix(axis.gain, new.gain), drag_per_s=mix(axis.drag_per_s, drag),
                   dead_time_s=mix(axis.dead_time_s, new.dead_time_s),
                   tau_s=mix(axis.tau_s, new.tau_s), jerk_max=mixed_jerk)


class ResponseIdentifier:
    """One vehicle: a window of (t, command sent, velocity) and its current model."""

    def __init__(self, autopilot: str, dt: float) -> None:
        self.dt = dt
        self.model = VehicleModel(autopilot, DEFAULTS.get(autopilot, DEFAULTS["unknown"]))
        self._t: deque[float] = deque(maxlen=WINDOW_TICKS + 1)
        self._v: deque[tuple[float, float, float]] = deque(maxlen=WINDOW_TICKS + 1)
        self._u: deque[tuple[float, float, float]] = deque(maxlen=WINDOW_TICKS + 1)
        self._since_fit = 0
        self._axis = 0

    def set_autopilot(self, autopilot: str) -> None:
        if autopilot != self.model.autopilot and not any(a.identified for a in self.model.axes):
            self.model = VehicleModel(autopilot, DEFAULTS.get(autopilot, DEFAULTS["unknown"]))

    def observe(self, t: float, velocity: Any, sent: Any) -> None:
        """Velocity seen at tick ``t`` and the command sent at it (None: none was)."""
        if velocity is None or sent is None:
            self._reset()
            return
        if self._t and not 0.3 * self.dt < t - self._t[-1] < MAX_GAP_TICKS * self.dt:
            self._reset()       # skipped ticks: the command history has a hole
        self._t.append(t)
        self._v.append((float(velocity[0]), float(velocity[1]), float(velocity[2])))
        self._u.append((float(sent[0]), float(sent[1]), float(sent[2])))
        self._since_fit += 1

    def _reset(self) -> None:
        self._t.clear()
        self._v.clear()
        self._u.clear()

    @property
    def due(self) -> bool:
        return len(self._t) >= MIN_TICKS + 1 and self._since_fit >= FIT_EVERY_TICKS

    def fit_axis(self) -> VehicleModel:
        """Refit the next axis from the window (one axis per call: a few ms); an axis without an
        acceptable fit keeps its model."""
        i = self._axis
        self._axis = (i + 1) % 3
        if self._axis == 0:
            self._since_fit = 0
        v = np.array([x[i] for x in self._v])
        u = np.array([x[i] for x in self._u])[:-1]   # the last command has no velocity after it
        result = fit_axis(u, v, self.dt, np.array(self._t))
        if accept(result):
            assert result is not None
            axes = list(self.model.axes)
            axes[i] = updated(axes[i], result)
            self.model = VehicleModel(self.model.autopilot, (axes[0], axes[1], axes[2]))
        return self.model

    def fit(self) -> VehicleModel:
        """Refit all three axes now."""
        for _ in range(3):
            self.fit_axis()
        return self.model


class VehicleModels:
    """The fleet's response models; the control loop's one call per tick is ``observe``."""

    def __init__(self, dt: float, enabled: bool = True) -> None:
        self.dt = dt
        self.enabled = enabled      # False: the models are kept and shown but not used
        self._ids: dict[int, ResponseIdentifier] = {}
        self._next = 0
        self._fitting: int | None = None

    def _get(self, sysid: int, autopilot: str) -> ResponseIdentifier:
        ident = self._ids.get(sysid)
        if ident is None:
            ident = self._ids[sysid] = ResponseIdentifier(autopilot, self.dt)
        else:
            ident.set_autopilot(autopilot)
        return ident

    def observe(self, t: float, snapshot: Mapping[int, Any],
                sent: Mapping[int, Any]) -> None:
        """Record this tick (``sent``: the setpoints that went out, by sysid) and refit one axis
        of at most one vehicle whose window is due (a vehicle keeps its turn for its 3 axes)."""
        for sysid, state in snapshot.items():
            ident = self._get(sysid, getattr(state, "autopilot", "unknown") or "unknown")
            ident.observe(t, getattr(state, "velocity", None), sent.get(sysid))
        current = self._ids.get(self._fitting) if self._fitting is not None else None
        if current is None or not current.due:
            due = [s for s in sorted(self._ids) if self._ids[s].due]
            self._fitting = None
            if not due:
                return
            self._next += 1
            self._fitting = due[self._next % len(due)]
            current = self._ids[self._fitting]
        current.fit_axis()

    def model(self, sysid: int, autopilot: str = "unknown") -> VehicleModel:
        ident = self._ids.get(sysid)
        if ident is None:
            return VehicleModel(autopilot, DEFAULTS.get(autopilot, DEFAULTS["unknown"]))
        return ident.model

    def command(self, sysid: int, accel: Any, velocity: Any, autopilot: str = "unknown",
                limit: float = math.inf) -> tuple[float, float, float]:
        """The setpoint that makes the vehicle fly ``accel``: ``(a + D v) / K`` per axis, its
        norm at most ``limit``. Unchanged when disabled or without a velocity."""
        a = (float(accel[0]), float(accel[1]), float(accel[2]))
        if not self.enabled or velocity is None:
            return a
        v = (float(velocity[0]), float(velocity[1]), float(velocity[2]))
        if not all(math.isfinite(x) for x in v):
            return a            # never turn a bad velocity into a NaN setpoint
        axes = self.model(sysid, autopilot).axes
        out = [(a[i] + axes[i].drag_per_s * v[i]) / axes[i].gain for i in range(3)]
        norm = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2)
        if norm > limit:
            out = [x * limit / norm for x in out]
        return out[0], out[1], out[2]

    def planning_jerk(self, autopilots: Mapping[int, str]) -> float | None:
        """The lowest jerk limit an autopilot of the fleet applies (ArduCopter's ~5 m/s³), by
        the per-autopilot table (stable: a change rebuilds the MPC problem), None if none."""
        limits = [DEFAULTS.get(a, DEFAULTS["unknown"])[0].jerk_max for a in autopilots.values()]
        finite = [j for j in limits if j is not None]
        return min(finite) if finite and self.enabled else None

    def to_json(self, sysid: int, autopilot: str = "unknown") -> dict[str, Any]:
        out = self.model(sysid, autopilot).to_json()
        out["used"] = self.enabled
        return out
