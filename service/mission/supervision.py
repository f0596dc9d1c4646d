"""Which vehicles of a mission the controller flies right now, and what the others are.

A vehicle is *engaged* once the mission put it in OFFBOARD (PX4) / GUIDED (ArduPilot). It stays
engaged while its link is up and its autopilot stays in that mode; when it leaves (a failsafe,
a pilot, a battery action, a lost link) it is *released* at once: planned around as a moving
obstacle, no longer planned with. The driver may re-engage it later (mission policy
``reengage``). Vehicles that could not be prepared at start are *excluded* from the mission.
No I/O: the driver feeds it snapshots and reports what it says as events.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

from service.control.obstacles import ObstacleRecord, vehicle_record

# After a mode switch is acknowledged, the HEARTBEAT carrying the new mode may be up to a
# heartbeat period (1 s) behind: a vehicle is only released for its mode once the new mode
# was seen, or when it was never seen within this (simulated s).
CONFIRM_GRACE_S = 3.0
OFFBOARD_MODES = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}

EventSink = Callable[[str, str, str, int | None], None]


def offboard_mode(state: Any) -> str:
    return OFFBOARD_MODES.get(getattr(state, "autopilot", ""), "OFFBOARD/GUIDED")


def in_offboard(state: Any) -> bool:
    """In the mode in which the autopilot follows our setpoints."""
    mode = getattr(state, "mode", "")
    name = getattr(state, "autopilot", "")
    if name in OFFBOARD_MODES:
        return bool(mode == OFFBOARD_MODES[name])
    return mode in OFFBOARD_MODES.values()


def usable(state: Any) -> bool:
    """Heard from, with a position and velocity."""
    return (state is not None and not state.lost and state.position is not None
            and state.velocity is not None)


def frame_known(state: Any) -> bool:
    """Its local-frame offset is known: position setpoints can be sent to it."""
    return getattr(state, "local_offset", None) is not None


def waiting_for(state: Any) -> str | None:
    """What the control loop still lacks from this vehicle, or None when it has everything."""
    if state is None:
        return "no heartbeat yet"
    if state.lost:
        return "link lost"
    if state.position is None or state.velocity is None:
        return "position (no GLOBAL_POSITION_INT fix yet)"
    if not frame_known(state):
        return "local frame origin (no HOME_POSITION / LOCAL_POSITION_NED yet)"
    return None


class Supervisor:
    """Engaged / released / excluded vehicles of the running mission."""

    def __init__(self, emit: EventSink, grace_s: float = CONFIRM_GRACE_S) -> None:
        self.emit = emit
        self.grace_s = grace_s
        self.engaged: dict[int, float] = {}      # sysid -> service time it was engaged
        self.confirmed: set[int] = set()         # engaged and seen in the offboard mode since
        self.released: dict[int, str] = {}       # mission vehicles we do not fly, and why
        self.excluded: dict[int, str] = {}       # left out of the mission at start, and why

    def reset(self) -> None:
        self.engaged.clear()
        self.confirmed.clear()
        self.released.clear()
        self.excluded.clear()

    def engage(self, sysid: int, t: float) -> None:
        self.engaged[sysid] = t
        self.confirmed.discard(sysid)
        self.released.pop(sysid, None)

    def exclude(self, sysid: int, why: str) -> None:
        self.engaged.pop(sysid, None)
        self.confirmed.discard(sysid)
        self.released.pop(sysid, None)
        self.excluded[sysid] = why
        self.emit("vehicle_excluded", f"vehicle {sysid} left out of the mission: {why}",
                  "warning", sysid)

    def release_all(self) -> None:
        """The autopilots take over (landing handover): nobody is flown any more."""
        self.engaged.clear()
        self.confirmed.clear()

    def update(self, snapshot: Mapping[int, Any], t: float) -> frozenset[int]:
        """Release engaged vehicles that left our control; returns the ones still flown."""
        for sysid, since in list(self.engaged.items()):
            st = snapshot.get(sysid)
            why: str | None = None
            if st is None or st.lost:
                why = "link lost"
            elif in_offboard(st):
                self.confirmed.add(sysid)
            elif sysid in self.confirmed or t - since > self.grace_s:
                why = f"left {offboard_mode(st)} (now {st.mode})"
            if why is not None:
                del self.engaged[sysid]
                self.confirmed.discard(sysid)
                self.released[sysid] = why
                self.emit("vehicle_released", f"vehicle {sysid} {why}: no longer flown by the "
                          "mission, avoided as a moving obstacle", "warning", sysid)
        return frozenset(self.engaged)

    def obstacles(self, snapshot: Mapping[int, Any], flown: frozenset[int], radius: float,
                  t: float, time_scale: float) -> tuple[ObstacleRecord, ...]:
        """Every heard-from vehicle we do not fly, at its reported position and velocity:
        released mission vehicles and foreign ones alike (the loop keeps those in sensing
        range). Lost ones are left to the lost-vehicle obstacles."""
        mono = time.monotonic()
        out = []
        for sysid, st in snapshot.items():
            if sysid in flown or not usable(st):
                continue
            age = max(0.0, mono - st.last_position_time) * time_scale if st.last_position_time \
                else 0.0
            why = "released" if sysid in self.released else "vehicle"
            out.append(vehicle_record(sysid, st.position, st.velocity, radius, age, t, why))
        return tuple(out)
