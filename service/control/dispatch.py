"""Stage 6 of the tick: what goes out to the vehicles.

Position keep-alive holds first (each vehicle the autopilot flies), then the decided
accelerations: all checked finite before any leaves (no vehicle gets a partial tick), each
mapped through the vehicle's identified response when there is one. A vehicle the bridge
cannot send to is reported and skipped; the others still get theirs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.control.decision import Decision
from service.control.demand import ControlDemand, Fleet, Vec3
from service.control.identification import VehicleModels
from service.control.snapshot import Snapshot, finite3
from service.control.start import Start, StartState

EventSink = Callable[[str, str, str, int | None], None]


class TickError(RuntimeError):
    """A tick computed something that must not be flown (e.g. a non-finite acceleration)."""


def send_holds(fleet: Fleet, demand: ControlDemand, start: StartState, on_event: EventSink
               ) -> None:
    """The demand's position holds; each vehicle held is the autopilot's, not ours."""
    for sysid, pos in demand.hold.items():
        hold = finite3(pos)
        if hold is None:
            raise TickError(f"non-finite hold position {pos} for vehicle {sysid}")
        try:
            fleet.send_position_hold(sysid, hold)
        except Exception as exc:   # e.g. its local-frame offset is not known yet
            on_event("fallback", f"vehicle {sysid}: no position hold sent: {exc}",
                     "warning", sysid)
        start.forget(sysid)


@dataclass(frozen=True)
class Sent:
    inputs: dict[int, list[float]]      # what was decided, per vehicle (report)
    sent: dict[int, Vec3]               # what went out, after the response mapping
    flown: dict[int, np.ndarray]        # the planned inputs flown (the next u_prev)


def check_finite(decision: Decision, sysids: tuple[int, ...]) -> None:
    bad = [s for i, s in enumerate(sysids) if not np.all(np.isfinite(decision.inputs[i]))]
    if bad:
        raise TickError(f"non-finite acceleration computed for vehicle(s) {bad} "
                        f"(source {decision.source})")


def send_inputs(fleet: Fleet, decision: Decision, sysids: tuple[int, ...],
                demand: ControlDemand, *, shadow: bool, snap: Snapshot, start: Start,
                models: VehicleModels | None, a_command_max: float, on_event: EventSink,
                record: Callable[[int, np.ndarray], None]) -> Sent:
    """Send ``decision``'s inputs to the vehicles the demand sends to (none in shadow mode:
    computed and recorded only); ``record`` logs each input flown (service time)."""
    check_finite(decision, sysids)
    inputs: dict[int, list[float]] = {}
    sent: dict[int, Vec3] = {}
    flown: dict[int, np.ndarray] = {}
    for i, s in enumerate(sysids):
        u = decision.inputs[i]
        inputs[s] = [float(v) for v in u]
        if s not in demand.send and not shadow:
            continue
        flown[s] = u
        if not shadow:
            a = (float(u[0]), float(u[1]), float(u[2]))
            if models is not None:
                # The estimated velocity: the drag term of the mapping would pass the
                # reported velocity's error on as acceleration.
                a = models.command(s, a, tuple(start.x0_est[i, 3:]),
                                   getattr(snap.states[s], "autopilot", "unknown"),
                                   a_command_max)
            try:
                fleet.send_acceleration(s, a)
            except Exception as exc:   # the vehicle vanished from the bridge
                on_event("fallback", f"vehicle {s}: no setpoint sent: {exc}", "warning", s)
                continue
            sent[s] = a
        record(s, u)
    return Sent(inputs, sent, flown)


def plans_of(decision: Decision, sysids: tuple[int, ...]) -> dict[int, list[list[float]]]:
    """Each vehicle's predicted positions over the horizon (the frames draw them)."""
    if decision.plan is None:
        return {}
    xs = np.asarray(decision.plan.x)
    return {s: xs[:, i, :3].round(3).tolist() for i, s in enumerate(sysids)}

