"""Forward prediction over the link delay (pure: arrays in, arrays out, no clock, no I/O).

A fix describes the vehicle when it was *sampled*, a downlink latency ago, and the setpoint
computed now acts only after the uplink latency and the autopilot's dead time. Planned from the
fix as if it were the state now, every tick starts from where the vehicle was a few hundred
milliseconds before its command will act (at 1.5 m/s and 0.2 s each way, 0.6 m and more), so
the controller keeps correcting errors that no longer exist and the fleet oscillates. Here the
fix is integrated forward from its sample time to the time the next setpoint takes effect,
under the accelerations already commanded and still in flight (the paper's future work on
delays; a Smith-predictor-like compensation).

The vehicle model per axis is ``v' = K u(t - dead_time) - D v``: a double integrator by default
(K = 1, D = 0, no dead time); an identified response model (gain, linear drag, dead time)
replaces the defaults where one is known.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

COMMAND_HOLD_S = 0.5    # an autopilot keeps a setpoint this long at most (PX4's offboard timeout)
MAX_LEAD_S = 1.5        # never predict further than this: the fix is then better not trusted
HISTORY_S = 3.0         # commands kept per vehicle


@dataclass(frozen=True)
class ResponseModel:
    """How a vehicle answers an acceleration setpoint u: ``v' = gain u(t - dead_time) - drag v``."""

    gain: float = 1.0
    drag: float = 0.0          # 1/s
    dead_time_s: float = 0.0

    def __post_init__(self) -> None:
        for name, lo in (("gain", 1e-3), ("drag", 0.0), ("dead_time_s", 0.0)):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= lo):
                raise ValueError(f"ResponseModel.{name} must be a finite number >= {lo}, got {v!r}")


DOUBLE_INTEGRATOR = ResponseModel()


class CommandLog:
    """The accelerations sent to each vehicle, with the (service) time each went out."""

    def __init__(self, keep_s: float = HISTORY_S) -> None:
        self.keep_s = keep_s
        self._log: dict[int, deque[tuple[float, np.ndarray]]] = {}

    def record(self, sysid: int, t: float, accel: Sequence[float] | np.ndarray) -> None:
        q = self._log.setdefault(sysid, deque())
        q.append((t, np.asarray(accel, dtype=float).reshape(3)))
        while len(q) > 1 and q[1][0] < t - self.keep_s:
            q.popleft()   # the newest one older than the window still defines u before it

    def forget(self, sysid: int) -> None:
        """The vehicle is no longer flown by acceleration (position hold, handed over)."""
        self._log.pop(sysid, None)

    def commands(self, sysid: int) -> list[tuple[float, np.ndarray]]:
        return list(self._log.get(sysid, ()))


def _segments(commands: Iterable[tuple[float, np.ndarray]], delay_s: float, t0: float,
              t1: float) -> list[tuple[float, np.ndarray]]:
    """(duration, acceleration) pieces over [t0, t1]: each command acts from its send time plus
    ``delay_s`` until the next one does, or for :data:`COMMAND_HOLD_S` at most; zero otherwise."""
    zero = np.zeros(3)
    acting = sorted(((t + delay_s, np.asarray(u, float)) for t, u in commands),
                    key=lambda c: c[0])
    # Breakpoints: effect times, and expiry times of commands that nothing replaced in time.
    changes: list[tuple[float, np.ndarray]] = []
    for i, (start, u) in enumerate(acting):
        changes.append((start, u))
        end = acting[i + 1][0] if i + 1 < len(acting) else math.inf
        if end - start > COMMAND_HOLD_S:
            changes.append((start + COMMAND_HOLD_S, zero))
    u_now = zero
    pieces: list[tuple[float, np.ndarray]] = []
    t = t0
    for start, u in changes:
        if start <= t0:
            u_now = u
            continue
        if start >= t1:
            break
        pieces.append((start - t, u_now))
        t, u_now = start, u
    pieces.append((t1 - t, u_now))
    return [(h, u) for h, u in pieces if h > 0.0]


def _advance(p: np.ndarray, v: np.ndarray, u: np.ndarray, h: float,
             model: ResponseModel) -> tuple[np.ndarray, np.ndarray]:
    a = model.gain * u
    d = model.drag
    if d * h < 1e-9:
        return p + v * h + 0.5 * a * h * h, v + a * h
    e = math.exp(-d * h)
    v_inf = a / d                       # the speed the drag settles at under this input
    return p + v_inf * h + (v - v_inf) * (1.0 - e) / d, v_inf + (v - v_inf) * e


def predict_state(x: Sequence[float], t_fix: float, t_target: float,
                  commands: Iterable[tuple[float, Sequence[float] | np.ndarray]], uplink_s: float,
                  model: ResponseModel = DOUBLE_INTEGRATOR) -> np.ndarray:
    """The state ``[p, v]`` (6,) at ``t_target`` from the fix ``x`` sampled at ``t_fix``.

    ``commands`` are (send time, acceleration) on the same clock; each acts on the vehicle
    ``uplink_s + model.dead_time_s`` after it was sent. ``t_target`` before ``t_fix`` (a fix
    stamped in the future by a clock estimate still settling) returns the fix unchanged; the
    lead is capped at :data:`MAX_LEAD_S`.
    """
    state = np.asarray(x, dtype=float).reshape(6)
    horizon = min(t_target - t_fix, MAX_LEAD_S)
    if not horizon > 0.0:
        return state.copy()
    p, v = state[:3].copy(), state[3:].copy()
    cmds = [(float(t), np.asarray(u, float)) for t, u in commands]
    for h, u in _segments(cmds, uplink_s + model.dead_time_s, t_fix, t_fix + horizon):
        p, v = _advance(p, v, u, h, model)
    return np.concatenate([p, v])


@dataclass(frozen=True)
class VehicleDelay:
    """What the predictor needs to know about one vehicle's link this tick (seconds)."""

    fix_age_s: float          # now - sample time of the fix
    uplink_s: float           # GCS -> autopilot
    model: ResponseModel = DOUBLE_INTEGRATOR

    @property
    def lead_s(self) -> float:
        """From now to when a setpoint sent now takes effect."""
        return self.uplink_s + self.model.dead_time_s


def predict_fleet(x0: np.ndarray, t_now: float, delays: Sequence[VehicleDelay],
                  commands: Sequence[Iterable[tuple[float, Sequence[float] | np.ndarray]]],
                  ) -> tuple[np.ndarray, float]:
    """Every row of ``x0`` (N, 6) moved to one common time, ``t_now`` plus the largest lead
    (the plan's step 0 is one instant for the whole fleet, so the separation constraints compare
    positions at the same time); returns the states and that lead."""
    if len(delays) != x0.shape[0] or len(commands) != x0.shape[0]:
        raise ValueError(f"predict_fleet: {x0.shape[0]} states, {len(delays)} delays, "
                         f"{len(commands)} command histories")
    lead = min(max((d.lead_s for d in delays), default=0.0), MAX_LEAD_S)
    out = np.array(x0, dtype=float, copy=True)
    for i, (d, cmds) in enumerate(zip(delays, commands, strict=True)):
        out[i] = predict_state(x0[i], t_now - d.fix_age_s, t_now + lead, cmds, d.uplink_s,
                               d.model)
    return out, lead


def command_segments(commands: Iterable[tuple[float, np.ndarray]], delay_s: float, t0: float,
                     t1: float) -> list[tuple[float, np.ndarray]]:
    """(duration, acceleration) pieces acting over [t0, t1] (see ``_segments``), for the state
    estimate's propagation between two fixes."""
    return _segments(commands, delay_s, t0, t1)


UNMODELLED_ACCEL = 1.0       # m/s²: what the prediction does not know (wind, drift, model error)
VELOCITY_ERROR = 0.15        # m/s: of the velocity it starts from (PX4's, filtered)
MAX_UNCERTAINTY_M = 0.3      # an older fix than this covers is a stale vehicle (planned around)


def position_uncertainty_m(horizon_s: float) -> float:
    """How far a vehicle may be from where it was predicted ``horizon_s`` (its fix's age plus
    the lead) ahead: ``VELOCITY_ERROR h + UNMODELLED_ACCEL h² / 2``, at most
    :data:`MAX_UNCERTAINTY_M`. 0.2 s links each way make it ~0.25 m, a fix a few lost packets
    old the cap; a nearby link (h ~0.2 s) a few centimetres. The loop grows the obstacles of
    the solve by it: the plan keeps r_drone + margin from an obstacle for where the vehicle
    may be, not only for where the prediction put it."""
    h = float(horizon_s)
    if not (math.isfinite(h) and h > 0.0):
        return 0.0
    return min(MAX_UNCERTAINTY_M, VELOCITY_ERROR * h + 0.5 * UNMODELLED_ACCEL * h * h)
