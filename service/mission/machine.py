"""Mission lifecycle as a pure state machine: no I/O, no clock.

Operator commands (start, pause, resume, abort, land, set) and progress events reported by the
driver (ready, airborne, reached, landed, failed) move it between the states of
:class:`MissionState`. A command that is not valid in the current state raises
:class:`MissionConflict` whose message says why (the API maps it to 409).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from service.errors import Conflict


class MissionState(StrEnum):
    IDLE = "idle"
    PREPARING = "preparing"      # waiting for vehicles, setpoint stream, mode switch, arming
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    PAUSED = "paused"            # holding in place with the controller, resumable
    HOLDING = "holding"          # mission reference finished, holding at the last waypoint
    LANDING = "landing"
    COMPLETED = "completed"
    ABORTED = "aborted"


S = MissionState

COMMANDS: tuple[str, ...] = ("start", "pause", "resume", "abort", "land", "set")

# Operator commands: state -> next state.
_COMMAND_TABLE: dict[str, dict[MissionState, MissionState]] = {
    "start": {S.IDLE: S.PREPARING, S.COMPLETED: S.PREPARING, S.ABORTED: S.PREPARING,
              S.HOLDING: S.PREPARING},
    "pause": {S.FLYING: S.PAUSED},
    "resume": {S.PAUSED: S.FLYING},
    "abort": {S.PREPARING: S.ABORTED, S.TAKING_OFF: S.LANDING, S.FLYING: S.LANDING,
              S.PAUSED: S.LANDING, S.HOLDING: S.LANDING, S.LANDING: S.LANDING},
    "land": {S.TAKING_OFF: S.LANDING, S.FLYING: S.LANDING, S.PAUSED: S.LANDING,
             S.HOLDING: S.LANDING},
    "set": {S.IDLE: S.IDLE, S.COMPLETED: S.COMPLETED, S.ABORTED: S.ABORTED,
            S.HOLDING: S.HOLDING},
}

# States in which the mission owns the vehicles (direct fleet commands must not fight it).
ACTIVE: tuple[MissionState, ...] = (S.PREPARING, S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING,
                                    S.LANDING)

# Driver-reported events.
_EVENT_TABLE: dict[str, dict[MissionState, MissionState]] = {
    "ready": {S.PREPARING: S.TAKING_OFF},
    "airborne": {S.TAKING_OFF: S.FLYING},
    "reached_hold": {S.FLYING: S.HOLDING},
    "reached_land": {S.FLYING: S.LANDING},
    "landed": {S.LANDING: S.COMPLETED},
    "failed": {S.PREPARING: S.ABORTED, S.TAKING_OFF: S.LANDING, S.FLYING: S.LANDING,
               S.PAUSED: S.LANDING, S.HOLDING: S.LANDING, S.LANDING: S.ABORTED},
    # The operator commanded the autopilots directly (fleet hold/land): the mission lets go.
    "handover": dict.fromkeys(ACTIVE, S.ABORTED),
    # The control loop could not tick: the watchdog holds the vehicles where they are.
    "stalled": dict.fromkeys((S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING), S.HOLDING),
}

_WHY = {
    "start": "a mission can only be started when idle, completed, aborted or holding",
    "pause": "only a flying mission can be paused",
    "resume": "only a paused mission can be resumed",
    "abort": "there is nothing to abort",
    "land": "the fleet is not airborne under mission control",
    "set": "the mission can only be changed when idle, completed, aborted or holding",
}


class MissionConflict(Conflict):
    """A command is not valid in the current state (HTTP 409)."""


@dataclass(frozen=True)
class Transition:
    before: MissionState
    after: MissionState
    cause: str          # command or event name
    message: str


class MissionMachine:
    """Current state, the reason for it, and whether the current landing is an abort."""

    def __init__(self) -> None:
        self.state = S.IDLE
        self.message = "no mission started"
        self.aborting = False

    def allowed(self) -> list[str]:
        return [c for c in COMMANDS if self.state in _COMMAND_TABLE[c]]

    def command(self, name: str, *, has_mission: bool = True) -> Transition:
        if name not in _COMMAND_TABLE:
            raise ValueError(f"unknown mission command {name!r}; known: {', '.join(COMMANDS)}")
        table = _COMMAND_TABLE[name]
        if self.state not in table:
            raise MissionConflict(f"cannot {name} while {self.state.value}: {_WHY[name]}")
        if name == "start" and not has_mission:
            raise MissionConflict("cannot start: no mission is set (PUT /api/mission first)")
        if name == "abort":
            self.aborting = True
        elif name in ("start", "land"):
            self.aborting = False
        return self._go(table[self.state], name, f"{name} requested")

    def event(self, name: str, message: str = "") -> Transition:
        if name not in _EVENT_TABLE:
            raise ValueError(f"unknown mission event {name!r}")
        table = _EVENT_TABLE[name]
        if self.state not in table:
            raise MissionConflict(f"event {name} is not expected while {self.state.value}")
        after = table[self.state]
        if name == "failed":
            self.aborting = True
        if name == "landed" and self.aborting:
            after = S.ABORTED
        return self._go(after, name, message or name)

    def _go(self, after: MissionState, cause: str, message: str) -> Transition:
        before = self.state
        self.state = after
        self.message = message
        return Transition(before, after, cause, message)

    @property
    def airborne_control(self) -> bool:
        """States in which the controller flies the fleet."""
        return self.state in (S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING)
