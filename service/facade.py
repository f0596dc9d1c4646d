"""The runtime as the API sees it: :class:`RuntimeStation` implements :class:`Station` over the
parts a :class:`service.runtime.Runtime` owns (:class:`Parts`, read at each call: the app may
be built before the runtime starts)."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

from mavlink_bridge import Bridge
from service import status
from service.broadcast import Broadcast
from service.config import ServiceConfig
from service.control.loop import ControlLoop
from service.control.obstacles import LostVehicles, ObstacleRecord, ObstacleStore
from service.control.settings import ControllerSettings
from service.control.watchdog import Watchdog
from service.mission.driver import MissionDriver
from service.mission.spec import MissionSpec
from service.operations import Operations
from service.playback import Playback
from service.station import (
    CommandResult,
    FleetOp,
    FleetView,
    Json,
    MissionCommand,
    MissionReport,
    Origin,
    ReplayCommand,
)


class Parts(Protocol):
    """What a running service holds (a :class:`service.runtime.Runtime`)."""

    config: ServiceConfig
    token: str | None
    settings: ControllerSettings
    obstacles: ObstacleStore
    hub: Broadcast
    bridge: Bridge | None
    loop: ControlLoop | None
    mission: MissionDriver | None
    ops: Operations | None
    watchdog: Watchdog | None
    playback: Playback
    lost: LostVehicles
    loop_restarts: int
    controller_kind: str
    engine_kind: str

    def now(self) -> float: ...

    async def switch_controller(self, controller: str, engine: str) -> None: ...

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: object) -> None: ...


class RuntimeStation:
    def __init__(self, runtime: Parts) -> None:
        self._rt = runtime
        self.config: ServiceConfig = runtime.config
        self.token: str | None = runtime.token
        self.settings: ControllerSettings = runtime.settings
        self.obstacles: ObstacleStore = runtime.obstacles
        self.hub: Broadcast = runtime.hub

    def now(self) -> float:
        return self._rt.now()

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: object) -> None:
        self._rt.emit(kind, message, level, vehicle, **extra)

    def _ops(self) -> Operations:
        ops = self._rt.ops
        assert ops is not None, "the runtime is not started"
        return ops

    # ---- fleet ---------------------------------------------------------------------------
    def fleet_view(self) -> FleetView:
        return self._ops().fleet_view()

    def fleet_origin(self) -> Origin | None:
        bridge = self._rt.bridge
        origin = bridge.origin if bridge is not None else None
        return origin if origin is not None else self.config.origin

    async def fleet_command(self, command: FleetOp, ids: list[int] | None,
                            altitude_m: float | None) -> list[CommandResult]:
        return await self._ops().fleet_command(command, ids, altitude_m)

    # ---- mission -------------------------------------------------------------------------
    def mission_status(self) -> MissionReport:
        return self._ops().mission_report()

    def set_mission(self, spec: MissionSpec) -> None:
        self._ops().set_mission(spec)

    def mission_command(self, command: MissionCommand) -> None:
        self._ops().mission_command(command)

    # ---- obstacles -----------------------------------------------------------------------
    def add_obstacle(self, record: ObstacleRecord) -> ObstacleRecord:
        rec = self.obstacles.add(record, self.now())
        self.emit("obstacle", f"obstacle {rec.id} added", "info", None)
        return self.obstacles.get(rec.id, self.now())

    def move_obstacle(self, obstacle_id: str, record: ObstacleRecord) -> ObstacleRecord:
        rec = self.obstacles.put(obstacle_id, record, self.now())
        self.emit("obstacle", f"obstacle {obstacle_id} moved", "info", None)
        return rec

    def remove_obstacle(self, obstacle_id: str) -> None:
        self._rt.lost.check_removable(obstacle_id, flying=self._ops().flying())
        self.obstacles.delete(obstacle_id)
        self.emit("obstacle", f"obstacle {obstacle_id} removed", "info", None)

    # ---- recordings and replay -----------------------------------------------------------
    def live_recording(self) -> tuple[Path, int] | None:
        bridge = self._rt.bridge
        return bridge.tlog_snapshot() if bridge is not None else None

    def replay_status(self) -> Json:
        return self._rt.playback.status()

    async def start_replay(self, name: str, speed: float, shadow: bool) -> Json:
        return await self._rt.playback.start(name, speed, shadow)

    async def replay_command(self, command: ReplayCommand) -> Json:
        return await self._rt.playback.command(command)

    def set_replay_speed(self, speed: float) -> Json:
        return self._rt.playback.set_speed(speed)

    def seek_replay(self, position_s: float) -> Json:
        return self._rt.playback.seek(position_s)

    # ---- status --------------------------------------------------------------------------
    # ---- controller kind and engine -----------------------------------------------------
    @property
    def controller_kind(self) -> str:
        return self._rt.controller_kind

    @property
    def engine_kind(self) -> str:
        return self._rt.engine_kind

    async def switch_controller(self, controller: str, engine: str) -> None:
        await self._rt.switch_controller(controller, engine)

    def metrics(self) -> Json:
        rt = self._rt
        assert rt.loop is not None, "the runtime is not started"
        stats = rt.bridge.stats() if rt.bridge is not None else None
        return status.metrics(rt.loop, stats, rt.watchdog, rt.loop_restarts)

    def health(self) -> Json:
        rt = self._rt
        mission = rt.mission
        shown = rt.ops.shown().snapshot() if rt.ops is not None else {}
        return status.health(rt.loop, rt.watchdog, shown,
                             mission.state.value if mission else "idle",
                             mission.machine.message if mission else None, rt.loop_restarts)
