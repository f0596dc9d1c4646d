"""What the API may ask of the service: the ``Station`` protocol and its typed results.

The routes in service/api talk to a ``Station`` only (``RuntimeDep``), never to the bridge, the
mission driver or the control loop behind it. :class:`service.runtime.Runtime` is the real one;
the dashboard tests run the real app on a small fake (tests/fake_station.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from mavlink_bridge import VehicleState
from service.broadcast import Broadcast
from service.config import ServiceConfig
from service.control.obstacles import ObstacleRecord, ObstacleStore
from service.control.settings import ControllerSettings
from service.mission.spec import MissionSpec

FleetOp = Literal["arm", "disarm", "takeoff", "land", "hold"]
MissionCommand = Literal["start", "pause", "resume", "abort", "land"]
ReplayCommand = Literal["pause", "resume", "stop"]
Origin = tuple[float, float, float]
Json = dict[str, Any]


@dataclass(frozen=True)
class Admission:
    """Heard but not (yet) admitted: not vehicles, shown so an operator sees who is talking."""

    candidates: tuple[Json, ...] = ()
    unadmitted_frames: int = 0
    sources: Mapping[str, Json] = field(default_factory=dict)


@dataclass(frozen=True)
class FleetView:
    """The vehicles shown (the replay's while one runs) and what is known about them."""

    vehicles: Mapping[int, VehicleState]
    response_models: Mapping[int, Json]
    origin: Origin | None
    admission: Admission | None = None


@dataclass(frozen=True)
class CommandResult:
    """One vehicle's outcome of a fleet command (``detail`` says why one failed)."""

    id: int
    command: FleetOp
    ok: bool
    detail: str


@dataclass(frozen=True)
class MissionReport:
    state: str
    spec: MissionSpec | None
    progress: float
    elapsed_s: float
    message: str
    allowed: list[str]
    reference_delay_s: float = 0.0
    controlled: list[int] = field(default_factory=list)
    released: Mapping[int, str] = field(default_factory=dict)
    excluded: Mapping[int, str] = field(default_factory=dict)


class Station(Protocol):
    """The service as the API sees it."""

    config: ServiceConfig
    token: str | None
    settings: ControllerSettings
    obstacles: ObstacleStore
    hub: Broadcast

    def now(self) -> float: ...

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: object) -> None: ...

    # fleet
    def fleet_view(self) -> FleetView: ...

    def fleet_origin(self) -> Origin | None: ...

    async def fleet_command(self, command: FleetOp, ids: list[int] | None,
                            altitude_m: float | None) -> list[CommandResult]: ...

    # mission
    def mission_status(self) -> MissionReport: ...

    def set_mission(self, spec: MissionSpec) -> None: ...

    def mission_command(self, command: MissionCommand) -> None: ...

    # obstacles (reads go to ``obstacles``; changes here, so each is announced)
    def add_obstacle(self, record: ObstacleRecord) -> ObstacleRecord: ...

    def move_obstacle(self, obstacle_id: str, record: ObstacleRecord) -> ObstacleRecord: ...

    def remove_obstacle(self, obstacle_id: str) -> None: ...

    # recordings and replay
    def live_recording(self) -> tuple[Path, int] | None: ...

    def replay_status(self) -> Json: ...

    async def start_replay(self, name: str, speed: float, shadow: bool) -> Json: ...

    async def replay_command(self, command: ReplayCommand) -> Json: ...

    def set_replay_speed(self, speed: float) -> Json: ...

    def seek_replay(self, position_s: float) -> Json: ...

    # status
    def metrics(self) -> Json: ...

    # controller kind and engine (GET/PUT /api/controller)
    @property
    def controller_kind(self) -> str: ...

    @property
    def engine_kind(self) -> str: ...

    async def switch_controller(self, controller: str, engine: str) -> None: ...

    def health(self) -> Json: ...
