"""Who may join the fleet: a system id is admitted only after it has proved to be a vehicle.

A vehicle's autopilot sends HEARTBEAT at 1 Hz from one address. Fuzzed, corrupted or forged
traffic rarely does that consistently, so a system id joins only after ``min_heartbeats``
heartbeats spanning at least ``min_span_s`` (vehicle seconds) from one source address, each
naming a vehicle ``MAV_TYPE`` (not a GCS, gimbal, camera, companion computer, ADS-B receiver...)
and a valid autopilot, from component 1 with a system id in 1..254. Until then its traffic is
counted per source address (:class:`SourceCounts`) and never charged to a vehicle.

Pure bookkeeping (no I/O); the caller passes the time, so tests and replays choose the clock.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass, field

from .codec import mavlink
from .types import Heartbeat, JSONObject

# Vehicles that can fly (or drive) a formation slot. Everything else a MAVLink network carries
# (GCS, antenna tracker, gimbal, camera, companion computer, ADS-B, servo, battery, GPS...) is not.
VEHICLE_TYPES: frozenset[int] = frozenset({
    mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_COAXIAL,
    mavlink.MAV_TYPE_HELICOPTER, mavlink.MAV_TYPE_AIRSHIP, mavlink.MAV_TYPE_GROUND_ROVER,
    mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_TYPE_SUBMARINE, mavlink.MAV_TYPE_HEXAROTOR,
    mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_TYPE_TRICOPTER, mavlink.MAV_TYPE_FLAPPING_WING,
    mavlink.MAV_TYPE_VTOL_DUOROTOR, mavlink.MAV_TYPE_VTOL_QUADROTOR,
    mavlink.MAV_TYPE_VTOL_TILTROTOR, mavlink.MAV_TYPE_VTOL_RESERVED2,
    mavlink.MAV_TYPE_VTOL_RESERVED3, mavlink.MAV_TYPE_VTOL_RESERVED4,
    mavlink.MAV_TYPE_VTOL_RESERVED5, mavlink.MAV_TYPE_PARAFOIL, mavlink.MAV_TYPE_DODECAROTOR,
    mavlink.MAV_TYPE_DECAROTOR, mavlink.MAV_TYPE_GENERIC_MULTIROTOR,
    mavlink.MAV_TYPE_VTOL_GYRODYNE,
})
VALID_AUTOPILOTS: frozenset[int] = frozenset(
    v for v in mavlink.enums["MAV_AUTOPILOT"] if v not in (mavlink.MAV_AUTOPILOT_INVALID,
                                                          mavlink.MAV_AUTOPILOT_ENUM_END))
AUTOPILOT_COMPONENT = 1
MAX_SOURCES = 1024          # per-address counters kept; spoofed addresses cannot exhaust memory
MAX_CANDIDATES = 1024
# A replay link feeds what was recorded: nothing is flown from it, and the recorded session
# already admitted its vehicles; the first valid vehicle heartbeat is enough there.
REPLAY_POLICY_HEARTBEATS = 1
# PX4 and ArduPilot send HEARTBEAT at 1 Hz. A system id heartbeating many times faster is a
# flood of forged frames, not an autopilot: its candidacy starts over (reason "rate"). Generous,
# so that a router's duplicates or a burst after a stalled link never keep a real vehicle out.
MAX_HEARTBEAT_HZ = 5.0


@dataclass(frozen=True)
class AdmissionPolicy:
    min_heartbeats: int = 3
    min_span_s: float = 1.0

    def __post_init__(self) -> None:
        if not (isinstance(self.min_heartbeats, int) and self.min_heartbeats >= 1):
            raise ValueError(f"admission min_heartbeats must be an int >= 1, got "
                             f"{self.min_heartbeats!r}")
        if not self.min_span_s >= 0:
            raise ValueError(f"admission min_span_s must be >= 0, got {self.min_span_s!r}")


@dataclass
class SourceCounts:
    """Traffic from one source address that is not (yet) a fleet vehicle's."""

    frames: int = 0
    heartbeats: int = 0
    rejected: dict[str, int] = field(default_factory=dict)   # reason -> heartbeats refused
    sysids: set[int] = field(default_factory=set)

    def as_dict(self) -> JSONObject:
        return {"frames": self.frames, "heartbeats": self.heartbeats,
                "rejected": dict(self.rejected), "sysids": len(self.sysids)}


@dataclass
class _Candidate:
    mav_type: int
    autopilot: int
    first_t: float
    count: int = 1
    last_t: float = 0.0


def heartbeat_problem(sysid: int, compid: int, msg: Heartbeat) -> str | None:
    """Why this HEARTBEAT cannot come from a fleet vehicle, or None if it can."""
    if not 1 <= sysid <= 254:
        return "system_id"
    if compid != AUTOPILOT_COMPONENT:
        return "component"
    if msg.type not in VEHICLE_TYPES:
        return "mav_type"
    if msg.autopilot not in VALID_AUTOPILOTS:
        return "autopilot"
    return None


class Admission:
    """Heartbeat-based admission; one per bridge. Sources are any hashable (link, address)."""

    def __init__(self, policy: AdmissionPolicy | None = None) -> None:
        self.policy = policy or AdmissionPolicy()
        self._candidates: dict[tuple[Hashable, int], _Candidate] = {}
        self._sources: dict[Hashable, SourceCounts] = {}
        self.frames = 0          # all frames not charged to a vehicle, over all sources

    def _source(self, source: Hashable) -> SourceCounts:
        s = self._sources.get(source)
        if s is None:
            if len(self._sources) >= MAX_SOURCES:
                self._sources.pop(next(iter(self._sources)))
            s = self._sources[source] = SourceCounts()
        return s

    def count(self, source: Hashable, sysid: int) -> SourceCounts:
        """Count one frame from ``source`` that no vehicle owns."""
        self.frames += 1
        s = self._source(source)
        s.frames += 1
        if len(s.sysids) < 256:
            s.sysids.add(sysid)
        return s

    def heartbeat(self, source: Hashable, sysid: int, compid: int, msg: Heartbeat, t: float,
                  policy: AdmissionPolicy | None = None) -> bool:
        """Count a HEARTBEAT from a not-yet-admitted ``sysid``; True once it is admitted
        (under ``policy`` if given, else this admission's own)."""
        s = self.count(source, sysid)
        s.heartbeats += 1
        why = heartbeat_problem(sysid, compid, msg)
        key = (source, sysid)
        if why is not None:
            s.rejected[why] = s.rejected.get(why, 0) + 1
            return False
        c = self._candidates.get(key)
        if c is None or c.mav_type != msg.type or c.autopilot != msg.autopilot or t < c.last_t:
            # A vehicle does not change its kind between heartbeats: start over.
            if c is None and len(self._candidates) >= MAX_CANDIDATES:
                self._candidates.pop(next(iter(self._candidates)))
            self._candidates[key] = _Candidate(msg.type, msg.autopilot, t, 1, t)
            c = self._candidates[key]
        else:
            c.count += 1
            c.last_t = t
            if c.count > 2 and c.count > MAX_HEARTBEAT_HZ * (t - c.first_t) + 2:
                s.rejected["rate"] = s.rejected.get("rate", 0) + 1
                self._candidates[key] = _Candidate(msg.type, msg.autopilot, t, 1, t)
                return False
        p = policy or self.policy
        if c.count >= p.min_heartbeats and c.last_t - c.first_t >= p.min_span_s:
            # The source's frames so far are no longer "unadmitted" traffic of unknown origin,
            # but they were not charged to the vehicle either: counts stay as they were.
            for k in [k for k in self._candidates if k[1] == sysid]:
                del self._candidates[k]
            return True
        return False

    def forget(self, sysid: int) -> None:
        for k in [k for k in self._candidates if k[1] == sysid]:
            del self._candidates[k]

    def candidates(self) -> list[JSONObject]:
        """System ids heard with plausible heartbeats but not admitted yet."""
        return [{"sysid": sysid, "source": str(src), "heartbeats": c.count,
                 "span_s": round(c.last_t - c.first_t, 3), "mav_type": c.mav_type,
                 "autopilot": c.autopilot}
                for (src, sysid), c in sorted(self._candidates.items(),
                                              key=lambda kv: (kv[0][1], str(kv[0][0])))]

    def sources(self) -> dict[str, JSONObject]:
        return {str(src): s.as_dict() for src, s in self._sources.items()}
