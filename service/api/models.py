"""Pydantic models of the REST API (docs/api.md); OpenAPI at /docs is generated from these."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]


class AuthInfo(BaseModel):
    required: bool


class FleetCommand(BaseModel):
    model_config = ConfigDict(extra="forbid")
    ids: list[int] | None = None
    altitude_m: float | None = Field(None, gt=0, le=500)


class Outcome(BaseModel):
    id: int
    command: str
    ok: bool
    detail: str


class FleetCommandResult(BaseModel):
    outcomes: list[Outcome]


class WaypointModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    position: Vec3
    speed: float = Field(gt=0, le=30, description="speed of the leg ending here, m/s")


class FormationModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    offsets: list[Vec3] | None = None
    spacing_m: float = Field(3.0, gt=0, le=100)


class MissionModel(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["waypoints", "case1", "case2"]
    altitude_m: float = Field(gt=0, le=500, description="formation altitude, m")
    waypoints: list[WaypointModel] = Field(default_factory=list)
    formation: FormationModel = Field(default_factory=FormationModel)
    end: Literal["hold", "land"] = "hold"


MissionStateName = Literal["idle", "preparing", "taking_off", "flying", "paused", "holding",
                           "landing", "completed", "aborted"]


class MissionStatus(BaseModel):
    state: MissionStateName
    mission: MissionModel | None
    progress: float
    elapsed_s: float
    message: str
    allowed: list[str]
    reference_delay_s: float = Field(0.0, description="how far the reference governor has held "
                                     "the mission reference back while the fleet lagged, s")


class ObstacleIn(BaseModel):
    """An obstacle as the operator gives it (``id`` and ``source`` are ignored if sent)."""

    model_config = ConfigDict(extra="ignore")
    kind: Literal["cylinder", "prism"]
    center: Vec2 | None = None
    radius: float | None = Field(None, gt=0)
    vertices: list[Vec2] | None = None
    velocity: Vec2 = (0.0, 0.0)
    z_min: float | None = None
    z_max: float | None = None


class ObstacleOut(BaseModel):
    id: str
    kind: Literal["cylinder", "prism"]
    center: Vec2 | None = None
    radius: float | None = None
    vertices: list[Vec2] | None = None
    velocity: Vec2
    z_min: float | None
    z_max: float | None
    source: Literal["scenario", "api", "lost_vehicle"]


class ObstacleList(BaseModel):
    obstacles: list[ObstacleOut]


class WeightsUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    q_pos: float | None = Field(None, ge=0)
    q_vel: float | None = Field(None, ge=0)
    r: float | None = Field(None, gt=0)
    terminal: Literal["lqr", "qn"] | None = None
    qn_scale: float | None = Field(None, gt=0, description="Qn = qn_scale * Q (terminal qn)")


class LimitsUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    a_max: float | None = Field(None, gt=0)
    v_max: float | None = Field(None, gt=0)
    jerk_max: float | None = Field(None, gt=0)


class AvoidanceParamsUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    r_drone: float | None = Field(None, gt=0)
    margin: float | None = Field(None, ge=0)
    l_danger: float | None = Field(None, gt=0)
    l_allowed: float | None = Field(None, ge=0)
    penalty_weight: float | None = Field(None, ge=0)
    barrier_weight: float | None = Field(None, ge=0)
    sensing_range: float | None = Field(None, gt=0)
    trust_region: float | None = Field(None, gt=0, description="polyhedral method: per-axis "
                                       "trust region around the linearisation point, m")
    penalty_backstop: bool | None = Field(None, description="penalty-linear: keep the polyhedral "
                                          "half-spaces as hard rows under the penalty")


class ControllerUpdate(BaseModel):
    """Partial update; read-only fields (dt, tick_hz, methods) are accepted and must not change."""

    model_config = ConfigDict(extra="forbid")
    formation: Literal["virtual", "consensus"] | None = None
    avoidance: str | None = None
    horizon: int | None = Field(None, ge=2, le=200)
    control_horizon: int | None = Field(None, ge=1, le=200)
    max_iter: int | None = Field(None, ge=1, le=10000)
    weights: WeightsUpdate | None = None
    limits: LimitsUpdate | None = None
    avoidance_params: AvoidanceParamsUpdate | None = None
    dt: float | None = None
    tick_hz: float | None = None
    methods: list[str] | None = None


class ReplayStart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    speed: float = Field(1.0, gt=0, le=100)
    shadow: bool = False


class ReplaySeek(BaseModel):
    model_config = ConfigDict(extra="forbid")
    position_s: float = Field(ge=0)


class ReplaySpeed(BaseModel):
    model_config = ConfigDict(extra="forbid")
    speed: float = Field(gt=0, le=100)


class ReplayStatus(BaseModel):
    active: bool
    name: str | None = None
    speed: float | None = None
    position_s: float | None = None
    duration_s: float | None = None
    paused: bool = False
    shadow: bool = False
