"""Replay of a recorded session through the live ingest path (the bridge with a ``replay://`` link).

No setpoint leaves during a replay (the replay link is read-only and the loop runs in shadow
mode). With ``shadow=True`` the controller recomputes, at every tick, what it would have sent,
flying the reference the session flew at that moment (rebuilt from the ``plan`` records of the
events log); the resulting plans are shown, never sent.
"""

from __future__ import annotations

import asyncio
import bisect
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.control.demand import IDLE, ControlDemand, FlightPlan
from service.errors import Conflict
from service.recording import events_path_for, read_events

_ENDS = ("-> landing", "-> completed", "-> aborted", "-> idle")


def replay_url(path: Path, speed: float) -> str:
    # mavlink_bridge takes the path verbatim (no percent-decoding).
    return f"replay://{Path(path).resolve()}?speed={speed:g}"


class SampledReference:
    """A reference given by samples every ``dt`` (linear interpolation; holds at the end)."""

    def __init__(self, dt: float, positions: np.ndarray, velocities: np.ndarray) -> None:
        self.pos = np.asarray(positions, float).reshape(-1, 3)
        self.vel = np.asarray(velocities, float).reshape(-1, 3)
        self.t = np.arange(len(self.pos)) * dt
        self.duration = float(self.t[-1]) if len(self.t) else 0.0

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, float))
        pos = np.stack([np.interp(t, self.t, self.pos[:, k]) for k in range(3)], axis=1)
        vel = np.stack([np.interp(t, self.t, self.vel[:, k]) for k in range(3)], axis=1)
        vel[t >= self.duration] = 0.0
        return pos, vel


@dataclass(frozen=True)
class _PlanRecord:
    t_unix: float
    time_scale: float
    plan: FlightPlan | None   # None: the mission stopped controlling here


def load_plan_timeline(events_path: Path) -> list[_PlanRecord]:
    """The phases the recorded session flew, in order, from its events log."""
    out: list[_PlanRecord] = []
    if not events_path.is_file():
        return out
    for rec in read_events(events_path):
        if rec.get("kind") == "plan" and rec.get("what") == "phase":
            ref = SampledReference(rec["dt"], np.array(rec["positions"]),
                                   np.array(rec["velocities"]))
            offsets = np.array(rec["offsets"], float).reshape(-1, 3)
            plan = FlightPlan(ref, tuple(rec["sysids"]), offsets, ref.pos[::10],
                              (0.0, 0.0), ref.pos[-1])
            out.append(_PlanRecord(rec["t_unix"], rec.get("time_scale", 1.0), plan))
        elif rec.get("kind") == "mission_state" and any(e in rec.get("message", "")
                                                         for e in _ENDS):
            out.append(_PlanRecord(rec["t_unix"], 1.0, None))
    return out


class ReplayController:
    """One replay: its bridge (owned, or the runtime's own in ``formation-gcs replay``)."""

    def __init__(self, path: Path, speed: float, shadow: bool, bridge: Any,
                 owns_bridge: bool) -> None:
        self.path = Path(path)
        self.name = self.path.name
        self.shadow = shadow
        self.bridge = bridge
        self.owns_bridge = owns_bridge
        self.timeline = load_plan_timeline(events_path_for(self.path))
        self._times = [r.t_unix for r in self.timeline]
        self.t0_unix: float | None = None
        self.plan: FlightPlan | None = None

    @classmethod
    async def open(cls, path: Path, speed: float, shadow: bool) -> ReplayController:
        from mavlink_bridge import Bridge, BridgeConfig

        bridge = Bridge(BridgeConfig(links=(replay_url(path, speed),)))
        await bridge.start()
        ctl = cls(path, speed, shadow, bridge, owns_bridge=True)
        await ctl.prepare()
        return ctl

    async def prepare(self) -> None:
        player = self.bridge.replay
        if player is not None and player.first_t_unix is not None:
            self.t0_unix = player.first_t_unix  # read once, by the player
            return
        from mavlink_bridge.replay import vehicle_records

        records = await asyncio.to_thread(vehicle_records, self.path)
        self.t0_unix = records[0].t_unix if records else None

    @property
    def player(self) -> Any:
        player = self.bridge.replay
        if player is None:
            raise Conflict("no replay link is open")
        return player

    def status(self) -> dict[str, Any]:
        p = self.bridge.replay
        # Played to the end: no longer active (a seek back starts it again).
        active = p is not None and not p.finished.is_set()
        return {"active": active, "name": self.name, "speed": p.speed if p else None,
                "position_s": p.position_s if p else None,
                "duration_s": p.duration_s if p else None,
                "paused": p.paused if p else False, "shadow": self.shadow}

    def demand(self, t: float, snapshot: Mapping[int, Any]) -> ControlDemand:
        """Shadow mode: the plan flown at this point of the recording; otherwise nothing."""
        self.plan = None
        if not self.shadow or self.t0_unix is None or self.bridge.replay is None:
            return IDLE
        t_rec = self.t0_unix + self.bridge.replay.position_s
        i = bisect.bisect_right(self._times, t_rec) - 1
        if i < 0 or self.timeline[i].plan is None:
            return IDLE
        rec = self.timeline[i]
        self.plan = rec.plan
        return ControlDemand(plan=rec.plan, t_ref=(t_rec - rec.t_unix) * rec.time_scale,
                             send=frozenset())

    def pause(self) -> None:
        self.player.pause()

    def resume(self) -> None:
        self.player.resume()

    def seek(self, position_s: float) -> None:
        self.player.seek(position_s)

    def set_speed(self, speed: float) -> None:
        self.player.set_speed(speed)

    async def stop(self) -> None:
        if self.owns_bridge:
            await self.bridge.stop()
