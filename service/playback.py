"""The service's replay slot (/api/replay): at most one recording played inside a running service.

While one plays, its bridge is the fleet shown and the one the control loop reads (in shadow
mode: nothing is sent to any vehicle); stopping it, or the end of its file, gives the live fleet
back. In ``formation-gcs replay`` the service itself is the replay (``attach``): its bridge is
the runtime's own, and it is stopped by stopping the process.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from mavlink_bridge import Bridge, TlogError, VehicleState
from mavlink_bridge.tasks import TaskSupervisor
from mavlink_bridge.tlog import check_tlog
from service.control.loop import ControlDemand
from service.errors import Conflict, InvalidField
from service.mission.plan import FlightPlan
from service.recording import resolve
from service.replay import ReplayController

Emit = Callable[..., None]


async def check_replayable(path: Path) -> None:
    """Refuse (422, naming why) a file that is empty or not a .tlog before opening a replay."""
    try:
        await asyncio.to_thread(check_tlog, path)
    except TlogError as exc:
        raise InvalidField("name", str(exc)) from None


class Playback:
    """``on_switch(bridge, shadow)`` tells the control loop which fleet to read (the replay's,
    or None for the live one again); ``watch(bridge)`` starts emitting a bridge's events;
    ``busy()`` names why no replay may start now (a mission flying), or None."""

    def __init__(self, record_dir: Path, running_tlog: Path | None, tasks: TaskSupervisor, *,
                 emit: Emit, busy: Callable[[], str | None],
                 on_switch: Callable[[Bridge | None], None],
                 watch: Callable[[Bridge], None]) -> None:
        self.record_dir = record_dir
        self.running_tlog = running_tlog
        self.tasks = tasks
        self.emit = emit
        self.busy = busy
        self.on_switch = on_switch
        self.watch = watch
        self.active: ReplayController | None = None

    @property
    def bridge(self) -> Bridge | None:
        return self.active.bridge if self.active is not None else None

    @property
    def plan(self) -> FlightPlan | None:
        return self.active.plan if self.active is not None else None

    def attach(self, ctl: ReplayController) -> None:
        """``formation-gcs replay``: the service's own bridge plays ``ctl``'s file."""
        self.active = ctl

    def status(self) -> dict[str, Any]:
        return self.active.status() if self.active is not None else {"active": False}

    def demand(self, t: float, snapshot: Mapping[int, VehicleState]) -> ControlDemand | None:
        """The replay's demand (the plan flown then, in shadow mode), or None: none plays."""
        return self.active.demand(t, snapshot) if self.active is not None else None

    def _require(self) -> ReplayController:
        if self.active is None:
            raise Conflict("no replay is running")
        return self.active

    async def start(self, name: str, speed: float, shadow: bool) -> dict[str, Any]:
        if self.active is not None:
            raise Conflict(f"a replay of {self.active.name} is already running: stop it first")
        why = self.busy()
        if why is not None:
            raise Conflict(why)
        path = resolve(self.record_dir, name)
        if self.running_tlog is not None and path.resolve() == self.running_tlog.resolve():
            raise Conflict("cannot replay the recording of the running session")
        await check_replayable(path)
        ctl = await ReplayController.open(path, speed, shadow)
        self.active = ctl
        self.on_switch(ctl.bridge)
        self.watch(ctl.bridge)
        self.tasks.spawn(self._end_at_end_of_file(ctl), "replay-end")
        self.emit("replay", f"replay of {name} started (speed {speed}, shadow {shadow})", "info")
        return ctl.status()

    async def _end_at_end_of_file(self, ctl: ReplayController) -> None:
        """A replay inside the service ends by itself once the whole file has been played."""
        player = ctl.bridge.replay
        if player is None:
            return
        await player.finished.wait()
        if self.active is ctl:
            await self.stop(f"replay of {ctl.name} finished: end of the recording")

    async def stop(self, why: str | None = None) -> None:
        ctl = self._require()
        if not ctl.owns_bridge:
            raise Conflict("this service is a replay: stop the process instead")
        self.active = None
        self.on_switch(None)
        await ctl.stop()
        self.emit("replay", why or f"replay of {ctl.name} stopped", "info")

    async def close(self) -> None:
        """At service stop: a replay's own bridge is stopped (the attached one is the runtime's)."""
        ctl, self.active = self.active, None
        if ctl is not None:
            await ctl.stop()

    async def command(self, command: str) -> dict[str, Any]:
        ctl = self._require()
        if command == "stop":
            await self.stop()
        elif command == "pause":
            ctl.pause()
        elif command == "resume":
            ctl.resume()
        else:
            raise InvalidField("command", f"unknown replay command {command!r}")
        return self.status()

    def set_speed(self, speed: float) -> dict[str, Any]:
        self._require().set_speed(speed)
        return self.status()

    def seek(self, position_s: float) -> dict[str, Any]:
        self._require().seek(position_s)
        return self.status()
