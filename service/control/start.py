"""Stage 3 of the tick: where a solve starts from.

The measured states, each PX4 velocity estimated from how the fixes move
(service.control.estimation), then moved from the fixes' sample times to when this tick's
setpoints take effect (delay compensation, service.control.prediction). It keeps the little
history that needs: the accelerations sent (``commands``) and the estimator's filters.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.control.demand import VehicleView, uplink_latency_s
from service.control.estimation import StateEstimator
from service.control.identification import VehicleModels
from service.control.prediction import (
    DOUBLE_INTEGRATOR,
    CommandLog,
    ResponseModel,
    VehicleDelay,
    predict_fleet,
)
from service.control.snapshot import Snapshot

MAX_DEAD_TIME_S = 0.3  # an identified autopilot dead time is trusted up to this (s)
# Autopilots whose reported velocity is estimated from the fixes instead: PX4's carries a
# correlated error. ArduCopter's is clean, and its jerk-limited, overshooting response is not
# the commanded acceleration the filter's model assumes, so its velocity is used as reported.
ESTIMATED_AUTOPILOTS = frozenset({"px4"})


@dataclass(frozen=True)
class Start:
    x0: np.ndarray          # (N, 6) measured (kept for the metrics)
    x0_est: np.ndarray      # velocities estimated, at the fixes' sample times
    x0_plan: np.ndarray     # predicted to when the setpoints act: what the solve starts from
    lead_s: float           # how far ahead x0_plan is of now (s)
    fix_ages: list[float]   # simulated s since each fix was sampled


def identified_response(models: VehicleModels | None, sysid: int,
                        st: VehicleView) -> ResponseModel:
    """The vehicle's response for the prediction, from its identified model: its dead time
    always; gain and drag only when the setpoint mapping does not already invert them.
    An identified dead time is the autopilot's own (fitted on the fixes' sample times and the
    commands' arrival, ``ResponseIdentifier.fit_job``): the prediction adds the link's delays."""
    if models is None:
        return DOUBLE_INTEGRATOR
    ax = models.model(sysid, getattr(st, "autopilot", "unknown") or "unknown").axes[0]
    dead = min(max(0.0, ax.dead_time_s), MAX_DEAD_TIME_S)
    # What the setpoint mapping leaves uninverted (all of it while the model is checked).
    gain, drag = models.uncompensated(sysid, getattr(st, "autopilot", "unknown") or "unknown")
    return ResponseModel(gain, drag, dead)


class StartState:
    """Estimate and predict the start of each solve (see the module docstring)."""

    def __init__(self, models: VehicleModels | None = None,
                 delay_compensation: Callable[[], bool] = lambda: True,
                 state_estimation: Callable[[], bool] = lambda: True) -> None:
        # Each vehicle's identified response (None: send the planned accelerations as they are).
        self.models = models
        self.delay_compensation = delay_compensation
        # Velocity from how the fixes move (service.control.estimation), not as reported.
        self.state_estimation = state_estimation
        self.estimator = StateEstimator()
        self.commands = CommandLog()         # accelerations sent, by vehicle (service time)
        # Identified per-vehicle responses (gain, drag, dead time); absent: from the models.
        self.response_models: dict[int, ResponseModel] = {}
        self.lead_s = 0.0                    # last tick's prediction lead (0 when off)

    def forget(self, sysid: int) -> None:
        """The autopilot flies ``sysid`` now (a position hold): not our commands."""
        self.commands.forget(sysid)
        self.estimator.forget(sysid)

    def delays(self, snap: Snapshot, sysids: tuple[int, ...],
               ages: list[float]) -> list[VehicleDelay]:
        """Each vehicle's fix age, uplink and response, for the estimate and the prediction."""
        out = []
        for s, age in zip(sysids, ages, strict=True):
            st = snap.states[s]
            uplink = uplink_latency_s(st) or 0.0
            model = self.response_models.get(s) or identified_response(self.models, s, st)
            out.append(VehicleDelay(age, max(0.0, uplink), model))
        return out

    def estimate(self, snap: Snapshot, sysids: tuple[int, ...], x0: np.ndarray,
                 delays: list[VehicleDelay]) -> np.ndarray:
        """The measured states with each velocity estimated from the fixes, the reported
        velocity and the accelerations commanded, at the fixes' sample times. Off: as they are."""
        if not self.state_estimation():
            return x0
        out = np.array(x0, dtype=float, copy=True)
        for i, (s, d) in enumerate(zip(sysids, delays, strict=True)):
            if getattr(snap.states[s], "autopilot", None) not in ESTIMATED_AUTOPILOTS:
                continue
            est = self.estimator.update(s, snap.t - d.fix_age_s, x0[i, :3], x0[i, 3:],
                                        self.commands.commands(s), d.lead_s, d.model)
            if np.all(np.isfinite(est)):
                out[i] = est
            else:
                self.estimator.forget(s)
        return out

    def predict(self, sysids: tuple[int, ...], x0: np.ndarray, t: float,
                delays: list[VehicleDelay]) -> tuple[np.ndarray, float]:
        """Delay compensation: the states moved from their fixes' sample times to when this
        tick's setpoints take effect; returns them and that lead (s). Off, or nothing known
        about the delays: the fixes as they are, lead 0."""
        if not self.delay_compensation():
            self.lead_s = 0.0
            return x0, 0.0
        out, lead = predict_fleet(x0, t, delays, [self.commands.commands(s) for s in sysids])
        if not np.all(np.isfinite(out)):
            self.lead_s = 0.0
            return x0, 0.0
        self.lead_s = lead
        return out, lead

    def start(self, snap: Snapshot, sysids: tuple[int, ...]) -> Start:
        """Where this tick's solve for ``sysids`` starts from."""
        x0 = snap.states_of(sysids)
        ages = snap.fix_ages(sysids)
        delays = self.delays(snap, sysids, ages)
        x0_est = self.estimate(snap, sysids, x0, delays)
        x0_plan, lead = self.predict(sysids, x0_est, snap.t, delays)
        return Start(x0, x0_est, x0_plan, lead, ages)
