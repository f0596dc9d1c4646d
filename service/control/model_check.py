"""The online check of a vehicle's response model, per axis: does the model explain the motion
clearly better than "the vehicle flies the command as sent"? (pure: arrays in, a verdict out).

Why: inverting a drag the vehicle does not have is positive velocity feedback
(``v' = a_plan + (D_model - D_true) v``); once ``D v`` exceeds the braking acceleration the
vehicle cannot be stopped. :class:`ModelCheck` keeps each axis ``checking`` (nothing inverted),
``confirmed`` (inverted in full) or ``rejected`` (not inverted, with an event), from the
evidence of :func:`check_axis` over the last 3 s of commands and fixes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

AXES = ("north", "east", "down")
CHECK_TICKS = 30                # window: the last 3 s of contiguous commanded ticks
CHECK_MAX_GAP_S = 0.5           # a setpoint older than this has timed out (PX4 offboard)
CHUNK_TICKS = 10                # residuals summed over 1 s: the velocity noise averages out
MIN_SEPARATION = 0.3            # m/s: RMS per chunk by which the two hypotheses must differ
REJECT_SEPARATION = 0.5         # ... to reject (a drag the vehicle lacks: ~speed x 1 s)
SCORE_MARGIN = 0.3              # the score (+1: model, -1: plain) must pass +-this to count
CONFIRM_RATIO = 1.5             # the other's residual this many times larger: evidence
REJECT_RATIO = 2.0              # (measured: a wrong drag 4-20x, a manoeuvre 1.2-1.7x)
CONFIRM_TICKS = 3               # consecutive ticks of evidence to apply the model in full
REJECT_TICKS = 4                # ... to stop applying it (faster: it is the unsafe direction)
READMIT_TICKS = 20              # ... to apply a rejected model again (hysteresis)
CAUTIOUS_FRACTION = 0.0         # how much of an unchecked model's drag and gain is inverted
HARMLESS_DRAG = 0.2             # a model this close to "flies the command" needs no check
HARMLESS_GAIN = 0.15


class AxisLike(Protocol):
    """What the check reads of an axis's model (service.control.identification.AxisModel)."""

    @property
    def gain(self) -> float: ...
    @property
    def drag_per_s(self) -> float: ...


Status = str     # "checking" | "confirmed" | "rejected"
FRACTION = {"checking": CAUTIOUS_FRACTION, "confirmed": 1.0, "rejected": 0.0}


@dataclass(frozen=True)
class CheckScore:
    """One axis's evidence this tick: residual RMS per 1 s chunk (m/s) of the model and of the
    plain hypothesis, how far apart their predictions are, and the score (+1 model, -1 plain)."""

    model_rms: float
    plain_rms: float
    separation: float
    score: float


def check_axis(t: np.ndarray, u: np.ndarray, v: np.ndarray, gain: float, drag: float,
               dead_time_s: float, p: np.ndarray | None = None,
               ages: np.ndarray | None = None, uplink_s: float = 0.0) -> CheckScore | None:
    """Which explains the velocities ``v`` (m + 1, at times ``t``) better under the commands
    ``u`` (m, held from sample k to k + 1): the model ``v' = gain u(t - dead_time) - drag v`` or
    the plain ``v' = u(t - dead_time)``. None when the window is too short.

    The drag term integrates the velocity over each interval: from the positions ``p`` (m + 1)
    when given, which is the true distance flown. PX4's reported velocity carries an error of
    ~0.2 m/s correlated over a second; integrated, that error looks like motion that met no
    drag, and near hover it made the plain hypothesis win on a vehicle with 1 /s of drag.

    Per interval the residual is the measured velocity increment minus the predicted one; they
    are summed over 1 s chunks (a reported velocity's error is correlated over ~1 s: differenced
    per tick it is ~1 m/s² of noise, summed over a chunk it is the difference of two samples).
    The score is ``(SSE_plain - SSE_model) / sum(delta^2)`` with ``delta`` the chunk difference
    of the two predictions: +1 when the model is right, -1 when the plain one is, noise about
    ``2 sigma / sqrt(sum delta^2)``.

    ``ages`` (m + 1): how old each tick's fix was (s, its autopilot time stamp), and
    ``uplink_s`` the setpoints' way to the vehicle. With them each velocity is placed at its
    sample time and each command acts from its send time plus the uplink and the dead time
    (:func:`acting_integral`): on a lossy, delayed link a tick often sees the same fix as the
    last one (no motion in that interval, then all of it in the next) or one 0.2-0.4 s old,
    and compared with the commands of the tick intervals those fixes made a correct model's
    residual 3x the plain one's (a PX4 model rejected in flight). A repeated fix then spans no
    time and adds nothing; a gap is one longer interval.
    """
    m = u.size
    n_chunks = m // CHUNK_TICKS
    if n_chunks < 2 or v.size != m + 1 or t.size != m + 1:
        return None
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v)) and np.all(np.isfinite(t))):
        return None
    if ages is not None and ages.size == m + 1 and np.all(np.isfinite(ages)):
        # Sample times, never going back (a fix older than one already seen adds nothing).
        s = np.maximum.accumulate(t - np.maximum(ages, 0.0))
        span = np.diff(s)
        acting = np.diff(acting_integral(t, u, s, dead_time_s + max(0.0, uplink_s)))
    else:
        span = np.diff(t)
        # The command acting in interval k is the one sent a dead time before its start.
        j = np.clip(np.searchsorted(t, t[:-1] - dead_time_s, side="right") - 1, 0, m - 1)
        acting = u[j] * span
    if p is not None and p.size == m + 1 and np.all(np.isfinite(p)):
        v_int = np.diff(p)
    else:
        v_int = 0.5 * (v[1:] + v[:-1]) * span
    measured = np.diff(v)
    r_model = measured - (gain * acting - drag * v_int)
    r_plain = measured - acting
    cut = m - n_chunks * CHUNK_TICKS          # the newest samples are kept whole
    rm = r_model[cut:].reshape(n_chunks, CHUNK_TICKS).sum(axis=1)
    rp = r_plain[cut:].reshape(n_chunks, CHUNK_TICKS).sum(axis=1)
    delta = rp - rm
    sep2 = float(delta @ delta)
    sse_m, sse_p = float(rm @ rm), float(rp @ rp)
    score = (sse_p - sse_m) / sep2 if sep2 > 1e-12 else 0.0
    return CheckScore(math.sqrt(sse_m / n_chunks), math.sqrt(sse_p / n_chunks),
                      math.sqrt(sep2 / n_chunks), score)


def acting_integral(t: np.ndarray, u: np.ndarray, at: np.ndarray, delay_s: float) -> np.ndarray:
    """The integral of the acting command from ``t[0] + delay_s`` to each time of ``at``: the
    command ``u[j]`` (m,) is sent at ``t[j]`` (m + 1 times) and acts from ``t[j] + delay_s``
    until the next one does; before the first (and after the last) the nearest is taken."""
    breaks = t + delay_s
    cum = np.concatenate([[0.0], np.cumsum(u * np.diff(t))])
    out = np.interp(at, breaks, cum)
    out = out + np.where(at < breaks[0], (at - breaks[0]) * u[0], 0.0)
    out = out + np.where(at > breaks[-1], (at - breaks[-1]) * u[-1], 0.0)
    return np.asarray(out)


def harmless(axis: AxisLike) -> bool:
    """A model so close to "flies the command" that inverting it cannot destabilise."""
    return axis.drag_per_s <= HARMLESS_DRAG and abs(axis.gain - 1.0) <= HARMLESS_GAIN


class ModelCheck:
    """One vehicle's online check of its model, per axis: ``checking`` (the model is inverted by
    :data:`CAUTIOUS_FRACTION`, none of it), ``confirmed`` (in full) or ``rejected`` (not at all)."""

    def __init__(self) -> None:
        self.status: list[Status] = ["checking"] * 3
        self.last: list[CheckScore | None] = [None] * 3
        self._run = [0, 0, 0]          # consecutive ticks: > 0 for the model, < 0 against it

    def fraction(self, i: int, axis: AxisLike) -> float:
        return 1.0 if harmless(axis) else FRACTION[self.status[i]]

    def update(self, i: int, axis: AxisLike, score: CheckScore | None) -> str | None:
        """Fold this tick's evidence for axis ``i`` in; returns a note when its status changes."""
        self.last[i] = score
        if score is None or score.separation < MIN_SEPARATION:
            return None                 # nothing moved enough to tell the hypotheses apart
        # Evidence needs the score and a clear ratio of the residuals: in a quick manoeuvre the
        # lag and the link's delay (modelled by neither) leave both hypotheses residuals of the
        # same size, which a small separation turns into a large score either way.
        if score.score > SCORE_MARGIN and score.plain_rms >= CONFIRM_RATIO * score.model_rms:
            self._run[i] = max(0, self._run[i]) + 1
        elif (score.score < -SCORE_MARGIN and score.model_rms >= REJECT_RATIO * score.plain_rms
              and score.separation >= REJECT_SEPARATION):
            self._run[i] = min(0, self._run[i]) - 1
        else:
            self._run[i] = 0
        old = self.status[i]
        new = old
        need = READMIT_TICKS if old == "rejected" else CONFIRM_TICKS
        if old != "confirmed" and self._run[i] >= need:
            new = "confirmed"
        elif old != "rejected" and self._run[i] <= -REJECT_TICKS and not harmless(axis):
            new = "rejected"
        if new == old:
            return None
        self.status[i] = new
        what = (f"{AXES[i]} axis: response model (gain {axis.gain:.2f}, drag "
                f"{axis.drag_per_s:.2f} /s) ")
        evidence = (f"velocity residual {score.model_rms:.2f} m/s per s against "
                    f"{score.plain_rms:.2f} for the plain command")
        if new == "rejected":
            return what + f"rejected ({evidence}): setpoints sent without inversion"
        return what + f"confirmed ({evidence}): inverted in full"

    def reset(self, i: int) -> None:
        """A new model for axis ``i`` (a fit was accepted, itself evidence from an excited
        window): its evidence count starts again and its status stands (a rejection until the
        new model earns its way back); the check goes on with the new model."""
        self._run[i] = 0

    def to_json(self, i: int, axis: AxisLike) -> dict[str, Any]:
        sc = self.last[i]
        return {"check": "confirmed" if harmless(axis) else self.status[i],
                "inverted_fraction": self.fraction(i, axis),
                "check_residual_m_s": None if sc is None else round(sc.model_rms, 4),
                "check_plain_residual_m_s": None if sc is None else round(sc.plain_rms, 4)}
