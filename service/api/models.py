"""Pydantic models of the REST API (docs/api.md); OpenAPI at /docs is generated from these.

Every number an operator sends is finite and within the physical bounds of service/bounds.py
(the table in docs/api.md), so it is refused here, naming the field, before anything changes.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from service import bounds as B
from service.schema import (
    AccelMax,
    Clearance,
    Distance,
    Down,
    DroneRadius,
    Horizon,
    JerkMax,
    MaxIter,
    North,
    ObstacleRadius,
    ObstacleSpeed,
    OffsetCoord,
    PenaltyWeight,
    SensingRange,
    TrustRegion,
    VelMax,
    Weight,
)

# Inputs: finite and bounded. NaN, Infinity and 1e400 (which JSON parses to inf) are refused.
# The geometry and controller field types are shared with the scenario files (service/schema.py).
Latitude = Annotated[float, Field(ge=-90, le=90)]
Longitude = Annotated[float, Field(ge=-180, le=180)]
AltitudeAMSL = Annotated[float, Field(ge=-1_000, le=B.DOWN_MAX_M)]
SystemId = Annotated[int, Field(ge=1, le=255)]
Vec3In = tuple[North, North, Down]
Vec2In = tuple[North, North]
GeoIn = tuple[Latitude, Longitude]
AltRef = Literal["home", "amsl"]

# Outputs: whatever the service holds (already validated on the way in).
Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]


class Input(BaseModel):
    """Base of request bodies: unknown keys refused, numbers finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class AuthInfo(BaseModel):
    required: bool


class FleetCommand(Input):
    ids: list[SystemId] | None = Field(None, max_length=B.VEHICLES_MAX)
    altitude_m: float | None = Field(None, gt=0, le=B.ALTITUDE_MAX_M)


class Outcome(BaseModel):
    id: int
    command: str
    ok: bool
    detail: str


class FleetCommandResult(BaseModel):
    outcomes: list[Outcome]


class WaypointIn(Input):
    """A waypoint in fleet NED (``position``) or in latitude/longitude (``lat``, ``lon``, ``alt``
    with ``alt_ref``: "home" = metres above the fleet origin, "amsl" = above mean sea level)."""

    position: Vec3In | None = None
    lat: Latitude | None = None
    lon: Longitude | None = None
    alt: AltitudeAMSL | None = Field(None, description="altitude, m (see alt_ref)")
    alt_ref: AltRef = "home"
    speed: float = Field(gt=0, le=B.SPEED_MAX_MPS, description="speed of the leg ending here, m/s")

    @model_validator(mode="after")
    def _one_frame(self) -> WaypointIn:
        geo = (self.lat, self.lon, self.alt)
        if self.position is None and None in geo:
            raise ValueError("give either position [x, y, z] (fleet NED) or lat, lon and alt")
        if self.position is not None and any(v is not None for v in geo):
            raise ValueError("give either position or lat/lon/alt, not both")
        return self

    @property
    def geo(self) -> bool:
        return self.position is None


class WaypointModel(BaseModel):
    position: Vec3
    speed: float = Field(description="speed of the leg ending here, m/s")


class FormationIn(Input):
    offsets: list[tuple[OffsetCoord, OffsetCoord, OffsetCoord]] | None = Field(
        None, max_length=B.VEHICLES_MAX)
    spacing_m: float = Field(3.0, gt=0, le=100)


class FormationModel(BaseModel):
    offsets: list[Vec3] | None = None
    spacing_m: float = 3.0


MissionType = Literal["waypoints", "case1", "case2"]


class MissionIn(Input):
    """``PUT /api/mission``: a mission, or ``plan`` = a QGroundControl .plan document whose
    waypoint items become the formation's path (then ``type`` defaults to "waypoints")."""

    type: MissionType = "waypoints"
    altitude_m: float | None = Field(None, gt=0, le=B.ALTITUDE_MAX_M,
                                     description="formation altitude, m (required without plan)")
    waypoints: list[WaypointIn] = Field(default_factory=list, max_length=B.WAYPOINTS_MAX)
    formation: FormationIn = Field(default_factory=FormationIn)
    end: Literal["hold", "land"] = "hold"
    plan: dict[str, object] | None = Field(None, description="a QGroundControl .plan (JSON)")
    reengage: bool | None = Field(None, description="re-engage a vehicle that left OFFBOARD/"
                                  "GUIDED or lost its link once it is back (null: the "
                                  "service's reengage policy, default true)")

    @model_validator(mode="after")
    def _plan_or_waypoints(self) -> MissionIn:
        if self.plan is not None and self.waypoints:
            raise ValueError("give either plan or waypoints, not both")
        if self.plan is not None and self.type != "waypoints":
            raise ValueError(f"a plan is a waypoints mission, not {self.type!r}")
        if self.plan is None and self.altitude_m is None:
            raise ValueError("altitude_m is required (unless a plan gives the path)")
        return self


class MissionModel(BaseModel):
    type: MissionType
    altitude_m: float = Field(description="formation altitude, m")
    waypoints: list[WaypointModel] = Field(default_factory=list)
    formation: FormationModel = Field(default_factory=FormationModel)
    end: Literal["hold", "land"] = "hold"
    reengage: bool | None = Field(None, description="re-engage a vehicle that left OFFBOARD/"
                                  "GUIDED or lost its link once it is back (null: the "
                                  "service's reengage policy, default true)")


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
    controlled: list[int] = Field(default_factory=list, description="vehicles the mission "
                                  "flies now (in OFFBOARD/GUIDED under our setpoints)")
    released: dict[str, str] = Field(default_factory=dict, description="mission vehicles not "
                                     "flown now (avoided as moving obstacles), and why")
    excluded: dict[str, str] = Field(default_factory=dict, description="vehicles left out of "
                                     "the mission at start, and why")


class ObstacleIn(Input):
    """An obstacle as the operator gives it (``id`` and ``source`` are ignored if sent).

    Horizontal geometry in fleet NED (``center``, ``vertices``) or in latitude/longitude
    (``center_geo``, ``vertices_geo`` as [lat, lon]); heights as NED ``z_min``/``z_max`` or as
    altitudes ``alt_min``/``alt_max`` (``alt_ref`` home or amsl)."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)
    kind: Literal["cylinder", "prism"]
    center: Vec2In | None = None
    center_geo: GeoIn | None = None
    radius: ObstacleRadius | None = None
    vertices: list[Vec2In] | None = Field(None, max_length=B.VERTICES_MAX)
    vertices_geo: list[GeoIn] | None = Field(None, max_length=B.VERTICES_MAX)
    velocity: tuple[ObstacleSpeed, ObstacleSpeed] = (0.0, 0.0)
    z_min: Down | None = None
    z_max: Down | None = None
    alt_min: AltitudeAMSL | None = None
    alt_max: AltitudeAMSL | None = None
    alt_ref: AltRef = "home"

    @model_validator(mode="after")
    def _consistent(self) -> ObstacleIn:
        if math.hypot(*self.velocity) > B.OBSTACLE_SPEED_MAX_MPS:
            raise ValueError(f"velocity: speed must be <= {B.OBSTACLE_SPEED_MAX_MPS} m/s")
        for ned, geo in (("center", "center_geo"), ("vertices", "vertices_geo"),
                         ("z_min", "alt_max"), ("z_max", "alt_min")):
            if getattr(self, ned) is not None and getattr(self, geo) is not None:
                raise ValueError(f"give either {ned} or {geo}, not both")
        return self

    @property
    def geo(self) -> bool:
        return any(v is not None for v in (self.center_geo, self.vertices_geo, self.alt_min,
                                           self.alt_max))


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


class WeightsUpdate(Input):
    q_pos: Weight | None = None
    q_vel: Weight | None = None
    r: Weight | None = None
    terminal: Literal["lqr", "qn"] | None = None
    qn_scale: Weight | None = Field(None, description="Qn = qn_scale * Q (terminal qn)")


class LimitsUpdate(Input):
    a_max: AccelMax | None = None
    v_max: VelMax | None = None
    jerk_max: JerkMax | None = None


class AvoidanceParamsUpdate(Input):
    r_drone: DroneRadius | None = None
    margin: Clearance | None = None
    l_danger: Distance | None = None
    l_allowed: Distance | None = None
    penalty_weight: PenaltyWeight | None = None
    barrier_weight: PenaltyWeight | None = None
    sensing_range: SensingRange | None = None
    # The API keeps the trust region finite (a scenario file may switch it off with inf).
    trust_region: Annotated[TrustRegion, Field(le=B.DISTANCE_MAX_M)] | None = Field(
        None, description="polyhedral method: per-axis trust region around the "
        "linearisation point, m")
    penalty_backstop: bool | None = Field(None, description="penalty-linear: keep the polyhedral "
                                          "half-spaces as hard rows under the penalty")


class ControllerUpdate(Input):
    """Partial update; read-only fields (dt, tick_hz, methods, controllers, engines) are accepted
    and must not change."""

    formation: Literal["virtual", "consensus"] | None = None
    avoidance: str | None = Field(None, max_length=64)
    # The live API has always refused a one-step horizon and max_iter 0 (scenario files take
    # the MPC's own bounds, 1 and 0).
    horizon: Annotated[Horizon, Field(ge=2)] | None = None
    control_horizon: Horizon | None = None
    max_iter: Annotated[MaxIter, Field(ge=1)] | None = None
    nlp_hessian: Literal["method", "exact", "limited-memory"] | None = Field(
        None, description="IPOPT's Hessian of the NLP methods; 'method': the method's own")
    weights: WeightsUpdate | None = None
    limits: LimitsUpdate | None = None
    avoidance_params: AvoidanceParamsUpdate | None = None
    delay_compensation: bool | None = None
    state_estimation: bool | None = None
    dt: float | None = None
    tick_hz: float | None = None
    methods: list[str] | None = Field(None, max_length=32)
    controller: Literal["centralized", "distributed"] | None = None
    engine: Literal["local", "process", "ray"] | None = None
    controllers: list[str] | None = Field(None, max_length=8)   # read-only, as GET shows them
    engines: list[str] | None = Field(None, max_length=8)


RecordingName = Annotated[str, Field(min_length=1, max_length=B.RECORDING_NAME_MAX)]


class ReplayStart(Input):
    name: RecordingName
    speed: float = Field(1.0, gt=0, le=B.REPLAY_SPEED_MAX)
    shadow: bool = False


class ReplaySeek(Input):
    position_s: float = Field(ge=0, le=B.REPLAY_POSITION_MAX_S)


class ReplaySpeed(Input):
    speed: float = Field(gt=0, le=B.REPLAY_SPEED_MAX)


class ReplayStatus(BaseModel):
    active: bool
    name: str | None = None
    speed: float | None = None
    position_s: float | None = None
    duration_s: float | None = None
    paused: bool = False
    shadow: bool = False
