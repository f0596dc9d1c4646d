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
(``observe``), fits one axis of at most one vehicle at a time in its own worker thread (a fit
is ~11 ms of numpy: it is submitted in one tick and its result applied in a later one, never
waited for), and maps a planned acceleration to the setpoint that makes the vehicle fly it
(``command``: ``(a_plan + D v) / K``, inverting gain and drag; the dead time is exposed,
``dead_time_s``, for the delay compensation).

Safety of the inversion (:class:`ModelCheck`): inverting a drag the vehicle does not have is
positive velocity feedback (``v' = a_plan + (D_model - D_true) v``), and once ``D v`` exceeds
the braking acceleration the vehicle can no longer be stopped (an ideal vehicle flown with
PX4's default 1 /s diverged by kilometres). So each axis's model is *checked* online against
the plain hypothesis "the vehicle flies the command" (K 1, D 0) on the last 3 s of commands
and velocities (:func:`check_axis`); the inversion is not applied until the model explains the
motion clearly better than the plain hypothesis (the take-off climb usually shows it within
seconds), in full once it has, and not at all again (an event says so) once the plain
hypothesis explains it clearly better. Whatever the model, the drag term is
at most two thirds of ``a_max`` (full planned braking stays braking) and the setpoint at most
``a_max`` plus that.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.signal import lfilter

from service.control.demand import uplink_latency_s
from service.control.model_check import (
    AXES,
    CHECK_MAX_GAP_S,
    CHECK_TICKS,
    CHUNK_TICKS,
    FRACTION,
    ModelCheck,
    Status,
    check_axis,
    harmless,
)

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
# The online check of the model in use: service/control/model_check.py (ModelCheck).
DRAG_TERM_MAX = 2.0 / 3.0       # of a_max: the most the drag compensation may add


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


def _jerk_limited(u: np.ndarray, counts: np.ndarray, jerk_steps: np.ndarray) -> np.ndarray:
    """(len(jerk_steps), sum(counts)): ``u`` (m,), each value held for ``counts`` fine samples,
    through rate limits of ``jerk_steps`` per sample (``s += clip(x - s, +-j)`` per sample).

    Within a held value the limiter ramps linearly to it, so each tick is one vector step
    rather than a Python loop over its fine samples: the fit runs in a thread beside the
    solver's, and what it holds the GIL for is what the solver waits.
    """
    out = np.empty((jerk_steps.size, int(counts.sum())))
    s = np.full(jerk_steps.size, float(u[0]))
    pos = 0
    k_all = np.arange(1, int(counts.max()) + 1, dtype=float)
    for x, c in zip(u, counts, strict=True):
        gap = x - s
        ramp = np.minimum(np.abs(gap)[:, None], jerk_steps[:, None] * k_all[None, :c])
        out[:, pos:pos + c] = s[:, None] + np.sign(gap)[:, None] * ramp
        s = out[:, pos + c - 1]
        pos += c
    return out


def fit_axis(u: np.ndarray, v: np.ndarray, dt: float, t: np.ndarray | None = None,
             sampled: np.ndarray | None = None) -> AxisFitResult | None:
    """Fit one axis from ``u`` (m, command held from tick k to k + 1) and ``v`` (m + 1,
    velocity seen at tick k), the ticks at ``t`` (m + 1; default every ``dt``: the real ticks
    jitter, and each command is held until the next one went out).

    ``sampled`` (m + 1): when each velocity was sampled, on the same clock, less the setpoints'
    uplink latency (``ResponseIdentifier.fit_job``). The fitted dead time is then the
    autopilot's own, not the age of the fix a tick happened to see (0-50 ms at 20 Hz telemetry,
    read at 10 Hz ticks: velocities misplaced by that much gave fitted drags 10-15 % off one
    flight in six). A fix seen again at a later tick spans no time and is dropped. Default: the
    velocities are taken at the tick times, and the dead time holds the link's delays.

    None when the window carries too little excitation (the command barely varied).
    """
    m = u.size
    if m < MIN_TICKS or v.size != m + 1 or not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
        return None
    if float(np.std(u)) < MIN_COMMAND_STD:
        return None
    h = dt / FINE
    t = np.arange(m + 1) * dt if t is None else np.asarray(t, dtype=float)
    idx = np.round((t - t[0]) / h).astype(int)                       # fine index of tick k
    if np.any(np.diff(idx) < 1):
        return None
    counts = np.diff(idx)
    if sampled is None:
        iv = idx
    else:
        sampled = np.asarray(sampled, dtype=float)
        if sampled.size != m + 1 or not np.all(np.isfinite(sampled)):
            return None
        # Fine index of each velocity's sample time: never after its tick, and only a fix newer
        # than every one before it is kept (a repeated or reordered fix adds nothing).
        iv = np.minimum(np.round((sampled - t[0]) / h).astype(int), idx)
        keep = np.ones(iv.size, dtype=bool)
        keep[1:] = iv[1:] > np.maximum.accumulate(iv)[:-1]
        iv, v = iv[keep], v[keep]
        if v.size < MIN_TICKS + 1:
            return None
    u_fine = np.repeat(u, counts)
    jerks = np.array(JERK_GRID)
    shaped = _jerk_limited(u, counts, jerks * h)                     # (J, n)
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
    ks = np.arange(k0, v.size - 1)
    y_target = v[k0 + 1:] - v[k0:-1]                                 # (S,)
    spans = (iv[k0 + 1:] - iv[k0:-1]) * h                            # sample intervals, s
    v_int = 0.5 * (v[k0 + 1:] + v[k0:-1]) * spans
    # int over interval k of w(t - L): cum[iv[k + 1] - d] - cum[iv[k] - d]; before the window
    # the command is taken as its first value (the filters' start state).
    hi = iv[ks + 1][None, :] - delays[:, None]                       # (D, S)
    lo = iv[ks][None, :] - delays[:, None]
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
    """One vehicle: a window of (t, command sent, velocity), its current model and its check."""

    def __init__(self, autopilot: str, dt: float) -> None:
        self.dt = dt
        self.model = VehicleModel(autopilot, DEFAULTS.get(autopilot, DEFAULTS["unknown"]))
        self.check = ModelCheck()
        self._t: deque[float] = deque(maxlen=WINDOW_TICKS + 1)
        self._v: deque[tuple[float, float, float]] = deque(maxlen=WINDOW_TICKS + 1)
        self._u: deque[tuple[float, float, float]] = deque(maxlen=WINDOW_TICKS + 1)
        self._age: deque[float | None] = deque(maxlen=WINDOW_TICKS + 1)
        self._since_fit = 0
        self._axis = 0
        # The check's own window: a late tick is no hole for it (the autopilot keeps the last
        # setpoint, and the residuals use the real intervals), only a setpoint stream that
        # stopped is.
        self._check_t: deque[float] = deque(maxlen=CHECK_TICKS + 1)
        self._check_v: deque[tuple[float, float, float]] = deque(maxlen=CHECK_TICKS + 1)
        self._check_u: deque[tuple[float, float, float]] = deque(maxlen=CHECK_TICKS + 1)
        self._check_p: deque[tuple[float, float, float] | None] = deque(maxlen=CHECK_TICKS + 1)
        # Each fix's age at its tick and the link's uplink latency: the check places the fixes
        # at their sample times (model_check.check_axis).
        self._check_age: deque[float | None] = deque(maxlen=CHECK_TICKS + 1)
        self._uplink_s = 0.0

    def set_autopilot(self, autopilot: str) -> None:
        if autopilot != self.model.autopilot and not any(a.identified for a in self.model.axes):
            self.model = VehicleModel(autopilot, DEFAULTS.get(autopilot, DEFAULTS["unknown"]))
            self.check = ModelCheck()

    def observe(self, t: float, velocity: Any, sent: Any, position: Any = None,
                age: float | None = None, uplink_s: float | None = None) -> list[str]:
        """Velocity (and position) seen at tick ``t`` and the command sent at it (None: none
        was); checks the model in use on the window and returns a note per axis whose check
        changed."""
        if velocity is None or sent is None:
            self._reset()
            self._reset_check()
            return []
        vel = (float(velocity[0]), float(velocity[1]), float(velocity[2]))
        cmd = (float(sent[0]), float(sent[1]), float(sent[2]))
        if self._t and not 0.3 * self.dt < t - self._t[-1] < MAX_GAP_TICKS * self.dt:
            self._reset()       # skipped ticks: the command history has a hole
        fix_age = None if age is None or not math.isfinite(age) else max(0.0, float(age))
        self._t.append(t)
        self._v.append(vel)
        self._u.append(cmd)
        self._age.append(fix_age)
        self._since_fit += 1
        if self._check_t and not 0.3 * self.dt < t - self._check_t[-1] < CHECK_MAX_GAP_S:
            self._reset_check()
        self._check_t.append(t)
        self._check_v.append(vel)
        self._check_u.append(cmd)
        pos = None
        if position is not None:
            pos = (float(position[0]), float(position[1]), float(position[2]))
        self._check_p.append(pos)
        self._check_age.append(fix_age)
        if uplink_s is not None and math.isfinite(uplink_s):
            self._uplink_s = max(0.0, float(uplink_s))
        return self._check()

    def _reset_check(self) -> None:
        self._check_t.clear()
        self._check_v.clear()
        self._check_u.clear()
        self._check_p.clear()
        self._check_age.clear()

    def _check(self) -> list[str]:
        if len(self._check_t) < 2 * CHUNK_TICKS + 1:
            return []
        t = np.array(self._check_t)
        v = np.array(self._check_v)
        u = np.array(self._check_u)[:-1]   # the newest command has no velocity after it yet
        p = None if any(x is None for x in self._check_p) else np.array(self._check_p)
        ages = (None if any(a is None for a in self._check_age)
                else np.array(self._check_age, float))
        notes = []
        for i, axis in enumerate(self.model.axes):
            if harmless(axis):
                continue
            # Default or identified (fitted on sample times too, fit_job), the dead time is the
            # autopilot's own: the fixes go to their sample times.
            score = check_axis(t, u[:, i], v[:, i], axis.gain, axis.drag_per_s,
                               axis.dead_time_s, None if p is None else p[:, i],
                               ages, self._uplink_s)
            note = self.check.update(i, axis, score)
            if note is not None:
                notes.append(note)
        notes.extend(self._share_confirmation())
        return notes

    def _share_confirmation(self) -> list[str]:
        """An autopilot's default model confirmed on one axis (the take-off climb shows it
        first) is the same airframe's on the others: they are inverted in full at once instead
        of after their own first seconds of motion. Their check goes on and still rejects."""
        axes = self.model.axes
        source = next((i for i in range(3) if self.check.status[i] == "confirmed"
                       and not axes[i].identified), None)
        if source is None:
            return []
        notes = []
        for j in range(3):
            if (self.check.status[j] == "checking" and not axes[j].identified
                    and axes[j].gain == axes[source].gain
                    and axes[j].drag_per_s == axes[source].drag_per_s):
                self.check.status[j] = "confirmed"
                notes.append(f"{AXES[j]} axis: default response model confirmed on the "
                             f"{AXES[source]} axis: inverted in full")
        return notes

    def _reset(self) -> None:
        self._t.clear()
        self._v.clear()
        self._u.clear()
        self._age.clear()

    @property
    def due(self) -> bool:
        return len(self._t) >= MIN_TICKS + 1 and self._since_fit >= FIT_EVERY_TICKS

    def fit_job(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """The next axis to refit and copies of its window (u, v, t, sampled), for ``fit_axis``
        to run anywhere (it touches nothing shared); ``apply_fit`` takes the result.

        ``sampled``: each fix's sample time (its tick less its age) less the uplink latency, so
        that the commands, which act from their send time plus the uplink, fit the autopilot's
        own dead time, the one the prediction and the check add the link's delays to. None
        when a fix in the window has no known age (no clock offset yet): then the fit is on
        tick times and its dead time holds the link's delays, which the prediction, knowing no
        age either, does not add again."""
        i = self._axis
        self._axis = (i + 1) % 3
        if self._axis == 0:
            self._since_fit = 0
        v = np.array([x[i] for x in self._v])
        u = np.array([x[i] for x in self._u])[:-1]   # the last command has no velocity after it
        t = np.array(self._t)
        sampled = None
        if all(a is not None for a in self._age):
            sampled = t - np.array(self._age, dtype=float) - self._uplink_s
        return i, u, v, t, sampled

    def apply_fit(self, i: int, result: AxisFitResult | None) -> VehicleModel:
        """Take a fit of axis ``i`` if it is acceptable; an axis without one keeps its model."""
        if accept(result):
            assert result is not None
            axes = list(self.model.axes)
            axes[i] = updated(axes[i], result)
            self.model = VehicleModel(self.model.autopilot, (axes[0], axes[1], axes[2]))
            self.check.reset(i)
        return self.model

    def fit_axis(self) -> VehicleModel:
        """Refit the next axis from the window now (one axis per call: a few ms)."""
        i, u, v, t, sampled = self.fit_job()
        return self.apply_fit(i, fit_axis(u, v, self.dt, t, sampled))

    def fit(self) -> VehicleModel:
        """Refit all three axes now."""
        for _ in range(3):
            self.fit_axis()
        return self.model


class VehicleModels:
    """The fleet's response models; the control loop's one call per tick is ``observe``.

    ``background`` (the service): the fits run in a single worker thread owned here, created
    on first use and shut down by :meth:`close` (the control loop closes it when it stops; a
    later ``observe`` starts a new one). Off (tests, offline tools): each fit runs inside
    ``observe``.
    """

    def __init__(self, dt: float, enabled: bool = True, background: bool = True) -> None:
        self.dt = dt
        self.enabled = enabled      # False: the models are kept and shown but not used
        self.background = background
        self._ids: dict[int, ResponseIdentifier] = {}
        self._next = 0
        self._fitting: int | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._pending: tuple[int, int, Future[AxisFitResult | None]] | None = None
        self.fits_applied = 0

    def _get(self, sysid: int, autopilot: str) -> ResponseIdentifier:
        ident = self._ids.get(sysid)
        if ident is None:
            ident = self._ids[sysid] = ResponseIdentifier(autopilot, self.dt)
        else:
            ident.set_autopilot(autopilot)
        return ident

    def observe(self, t: float, snapshot: Mapping[int, Any],
                sent: Mapping[int, Any]) -> list[tuple[int, str]]:
        """Record this tick (``sent``: the setpoints that went out, by sysid), check each model
        in use, apply a fit that finished since the last tick and start the next one (one axis
        of at most one vehicle whose window is due; a vehicle keeps its turn for its 3 axes).
        Returns (sysid, note) for each model check that changed its verdict."""
        notes: list[tuple[int, str]] = []
        for sysid, state in snapshot.items():
            ident = self._get(sysid, getattr(state, "autopilot", "unknown") or "unknown")
            for note in ident.observe(t, getattr(state, "velocity", None), sent.get(sysid),
                                      getattr(state, "position", None),
                                      getattr(state, "fix_age_s", None),
                                      uplink_latency_s(state)):
                notes.append((sysid, note))
        if self._pending is not None:
            # A fit landed (applied now) or is still running: the next starts a tick later at
            # the earliest, so the fit thread takes at most every other tick from the solver's.
            self._collect()
            return notes
        current = self._ids.get(self._fitting) if self._fitting is not None else None
        if current is None or not current.due:
            due = [s for s in sorted(self._ids) if self._ids[s].due]
            self._fitting = None
            if not due:
                return notes
            self._next += 1
            self._fitting = due[self._next % len(due)]
            current = self._ids[self._fitting]
        assert self._fitting is not None
        i, u, v, times, sampled = current.fit_job()
        if not self.background:
            current.apply_fit(i, fit_axis(u, v, self.dt, times, sampled))
            self.fits_applied += 1
            return notes
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1,
                                                thread_name_prefix="vehicle-model-fit")
        self._pending = (self._fitting, i, self._executor.submit(fit_axis, u, v, self.dt, times,
                                                                     sampled))
        return notes

    def _collect(self) -> None:
        """Apply the background fit if it has finished."""
        if self._pending is None:
            return
        sysid, i, future = self._pending
        if not future.done():
            return
        self._pending = None
        ident = self._ids.get(sysid)
        try:
            result = future.result()
        except Exception:  # a fit that raised is no fit: the model stays what it was
            result = None
        if ident is not None:
            ident.apply_fit(i, result)
            self.fits_applied += 1

    @property
    def fitting(self) -> bool:
        """A background fit is running."""
        return self._pending is not None and not self._pending[2].done()

    def close(self) -> None:
        """Stop the worker thread (a running fit finishes on its own and is dropped)."""
        executor, self._executor = self._executor, None
        self._pending = None
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)

    def seed(self, sysid: int, autopilot: str, *, model: VehicleModel | None = None,
             status: Sequence[Status] | None = None) -> None:
        """Start vehicle ``sysid`` from what is already known instead of the autopilot's
        default: ``model`` (e.g. identified on an earlier flight of the airframe) and/or each
        axis's check verdict ``status`` (``checking`` / ``confirmed`` / ``rejected``). The
        online identification and check go on from there as after a fit: a seeded verdict
        stands until the evidence changes it."""
        if model is not None and model.autopilot != autopilot:
            raise ValueError(f"vehicle {sysid}: model for autopilot {model.autopilot!r}, "
                             f"seeded as {autopilot!r}")
        if status is not None:
            bad = [x for x in status if x not in FRACTION]
            if len(status) != 3 or bad:
                raise ValueError(f"vehicle {sysid}: status needs one of {sorted(FRACTION)} "
                                 f"for each of the 3 axes, got {list(status)!r}")
        ident = self._get(sysid, autopilot)
        if model is not None:
            ident.model = model
        if status is not None:
            ident.check.status = list(status)
        if model is not None or status is not None:
            for i in range(3):
                ident.check.reset(i)

    def model(self, sysid: int, autopilot: str = "unknown") -> VehicleModel:
        ident = self._ids.get(sysid)
        if ident is None:
            return VehicleModel(autopilot, DEFAULTS.get(autopilot, DEFAULTS["unknown"]))
        return ident.model

    def check_status(self, sysid: int) -> tuple[Status, ...]:
        """Each axis's model check (``checking`` / ``confirmed`` / ``rejected``), as shown."""
        return tuple(self._check(sysid).status)

    def _check(self, sysid: int) -> ModelCheck:
        ident = self._ids.get(sysid)
        return ident.check if ident is not None else ModelCheck()

    def command(self, sysid: int, accel: Any, velocity: Any, autopilot: str = "unknown",
                limit: float = math.inf) -> tuple[float, float, float]:
        """The setpoint that makes the vehicle fly ``accel``: ``(a + D v) / K`` per axis with
        the part of K - 1 and D its check allows; the drag term at most ``DRAG_TERM_MAX *
        limit`` per axis and the norm at most ``(1 + DRAG_TERM_MAX) * limit`` (the loop passes
        a_max). Unchanged
        when disabled or without a velocity."""
        a = (float(accel[0]), float(accel[1]), float(accel[2]))
        if not self.enabled or velocity is None:
            return a
        v = (float(velocity[0]), float(velocity[1]), float(velocity[2]))
        if not all(math.isfinite(x) for x in v):
            return a            # never turn a bad velocity into a NaN setpoint
        axes = self.model(sysid, autopilot).axes
        check = self._check(sysid)
        drag_cap = DRAG_TERM_MAX * limit
        out = []
        for i in range(3):
            f = check.fraction(i, axes[i])
            gain = 1.0 + f * (axes[i].gain - 1.0)
            drag_term = min(max(f * axes[i].drag_per_s * v[i], -drag_cap), drag_cap)
            out.append((a[i] + drag_term) / gain)
        # The plan's own acceleration (at most a_max) plus the bounded drag term: capping the sum
        # at a_max would leave a vehicle with real drag unable to fly the plan it was given (the
        # PX4 fleet trailed its slots by ~1 m whenever the reference sped up).
        cap = (1.0 + DRAG_TERM_MAX) * limit
        norm = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2)
        if norm > cap:
            out = [x * cap / norm for x in out]
        return out[0], out[1], out[2]

    def uncompensated(self, sysid: int, autopilot: str = "unknown",
                      axis: int = 0) -> tuple[float, float]:
        """(gain, drag) of the response the setpoint mapping leaves to the vehicle on ``axis``,
        for the prediction over the delay: (1, 0) when inverted in full or rejected (the model
        is not believed), the model itself while it is being checked (believed, not yet
        inverted); the model when the mapping is off."""
        ax = self.model(sysid, autopilot).axes[axis]
        if not self.enabled:
            return ax.gain, ax.drag_per_s
        f = self._check(sysid).fraction(axis, ax)
        if self._check(sysid).status[axis] == "rejected" and not harmless(ax):
            return 1.0, 0.0
        gain = ax.gain / (1.0 + f * (ax.gain - 1.0))
        return max(gain, 1e-3), max(0.0, (1.0 - f) * ax.drag_per_s)

    def planning_jerk(self, autopilots: Mapping[int, str]) -> float | None:
        """The lowest jerk limit an autopilot of the fleet applies (ArduCopter's ~5 m/s³), by
        the per-autopilot table (stable: a change rebuilds the MPC problem), None if none."""
        limits = [DEFAULTS.get(a, DEFAULTS["unknown"])[0].jerk_max for a in autopilots.values()]
        finite = [j for j in limits if j is not None]
        return min(finite) if finite and self.enabled else None

    def to_json(self, sysid: int, autopilot: str = "unknown") -> dict[str, Any]:
        model = self.model(sysid, autopilot)
        out = model.to_json()
        check = self._check(sysid)
        for i, name in enumerate(AXES):
            out["axes"][name].update(check.to_json(i, model.axes[i]))
        out["used"] = self.enabled
        return out
