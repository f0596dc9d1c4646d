"""The tables of a scenario file (TOML) as pydantic models: the file format, key by key.

service/scenario.py validates a file against :class:`ScenarioFile` once and builds the frozen
:class:`~service.scenario.Scenario` from it. Field types and bounds are the ones the REST API
uses (service/schema.py); the MPC sub-tables hold exactly the fields of the dataclasses they
fill (tests/test_scenario.py checks that they stay in step).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field

from service.mpc import AvoidanceParams, Limits, MPCConfig, Weights
from service.schema import (
    AccelMax,
    Bound,
    Clearance,
    Distance,
    Down,
    DroneRadius,
    Flag,
    Horizon,
    Integer,
    JerkMax,
    MaxIter,
    NonNegative,
    North,
    Number,
    ObstacleRadius,
    ObstacleSpeed,
    OffsetCoord,
    PenaltyWeight,
    Positive,
    SensingRange,
    Table,
    Text,
    TrustRegion,
    VelMax,
    Weight,
)
from service.simulation.plant import PlantConfig

Count = Annotated[int, Field(strict=True, ge=1)]
Vec2 = tuple[Number, Number]
Position = tuple[North, North, Down]           # fleet NED, within the API's bounds
Offset = tuple[OffsetCoord, OffsetCoord, OffsetCoord]
Box = tuple[Bound, Bound, Bound]
Positions = Annotated[list[Position], Field(min_length=1)]
Offsets = Annotated[list[Offset], Field(min_length=1)]


class LimitsTable(Table):
    a_max: AccelMax = Limits.a_max
    v_max: VelMax = Limits.v_max
    jerk_max: JerkMax = Limits.jerk_max
    p_min: Box = Limits.p_min
    p_max: Box = Limits.p_max


class WeightsTable(Table):
    q_pos: Weight = Weights.q_pos
    q_vel: Weight = Weights.q_vel
    r: Weight = Weights.r
    terminal: Literal["lqr", "qn"] = Weights.terminal
    qn_scale: Weight = Weights.qn_scale


class AvoidanceParamsTable(Table):
    r_drone: DroneRadius = AvoidanceParams.r_drone
    margin: Clearance = AvoidanceParams.margin
    l_danger: Distance = AvoidanceParams.l_danger
    l_allowed: Distance = AvoidanceParams.l_allowed
    penalty_weight: PenaltyWeight = AvoidanceParams.penalty_weight
    barrier_weight: PenaltyWeight = AvoidanceParams.barrier_weight
    sensing_range: SensingRange = AvoidanceParams.sensing_range
    trust_region: TrustRegion = AvoidanceParams.trust_region
    penalty_backstop: Flag = AvoidanceParams.penalty_backstop


class MPCSettings(Table):
    """``[mpc]`` without ``tuning``; also each ``[mpc.tuning.<method>]``."""

    dt: Positive = MPCConfig.dt
    horizon: Horizon = MPCConfig.horizon
    control_horizon: Horizon = MPCConfig.control_horizon
    formation: Literal["virtual", "consensus"] = MPCConfig.formation
    avoidance: Text = MPCConfig.avoidance
    max_iter: MaxIter = MPCConfig.max_iter
    nlp_hessian: Literal["method", "exact", "limited-memory"] = MPCConfig.nlp_hessian
    limits: LimitsTable = LimitsTable()
    weights: WeightsTable = WeightsTable()
    avoidance_params: AvoidanceParamsTable = AvoidanceParamsTable()


class MPCTable(MPCSettings):
    #: Per-method settings merged field by field over the common ones (the penalty methods
    #: need their own weights, paper Sec. IV): ``[mpc.tuning.penalty-linear.avoidance_params]``.
    tuning: dict[str, MPCSettings] = Field(default_factory=dict)


# --------------------------------------------------------------------------------- formation

class PolygonShape(Table):
    """``count`` drones on a horizontal circle of ``radius``, the first at ``angle_deg`` from
    the forward axis towards the right (a square at 45 degrees: count = 4, angle_deg = 45)."""

    shape: Literal["polygon"]
    count: Count
    radius: NonNegative
    angle_deg: Number = 0.0


class GridShape(Table):
    """``rows`` x ``cols`` drones ``spacing`` apart, centred on the reference point."""

    shape: Literal["grid"]
    rows: Count
    cols: Count
    spacing: NonNegative


class OffsetsShape(Table):
    """An explicit list of [forward, right, down] offsets."""

    shape: Literal["offsets"]
    offsets: Offsets


class PolygonFormation(PolygonShape):
    edges: list[tuple[Integer, Integer]] | None = None   # consensus graph (default: complete)


class GridFormation(GridShape):
    edges: list[tuple[Integer, Integer]] | None = None


class OffsetsFormation(OffsetsShape):
    edges: list[tuple[Integer, Integer]] | None = None


Shape = Annotated[PolygonShape | GridShape | OffsetsShape, Field(discriminator="shape")]
FormationTable = Annotated[PolygonFormation | GridFormation | OffsetsFormation,
                           Field(discriminator="shape")]


class InitialTable(Table):
    """Where the drones start: explicit ``positions``, a ``shape`` about the reference's start
    (the keys of a formation shape), or (neither) on the formation at t = 0; plus jitter."""

    positions: Positions | None = None
    jitter_m: NonNegative = 0.0
    shape: Literal["polygon", "grid", "offsets"] | None = None
    # The keys of the shape: checked against the shape's model once ``shape`` is known
    # (scenario._initial_states), so here they are only known names.
    count: Any = None
    radius: Any = None
    angle_deg: Any = None
    rows: Any = None
    cols: Any = None
    spacing: Any = None
    offsets: Any = None


SHAPE_KEYS = ("count", "radius", "angle_deg", "rows", "cols", "spacing", "offsets")


# --------------------------------------------------------------------------------- reference

class StaticReferenceTable(Table):
    kind: Literal["static"]
    position: Position


class WaypointsReferenceTable(Table):
    kind: Literal["waypoints"]
    waypoints: Positions
    speed: Number | None = None              # every leg; or
    speeds: list[Number] | None = None       # one per leg
    start_time: NonNegative = 0.0
    accel: Number = 1.0


class GaussianReferenceTable(Table):
    """y = y0 + amplitude exp(-(x - x_center)^2 / (2 sigma^2)) at z = -altitude (paper Case 1)."""

    kind: Literal["gaussian"]
    x_start: Number
    x_end: Number
    amplitude: Number
    x_center: Number
    sigma: Number
    speed: Number
    altitude: Number = 10.0
    y0: Number = 0.0
    start_time: NonNegative = 0.0
    accel: Number = 1.0


ReferenceTable = Annotated[
    StaticReferenceTable | WaypointsReferenceTable | GaussianReferenceTable,
    Field(discriminator="kind")]


# --------------------------------------------------------------------------------- obstacles

class _ObstacleTable(Table):
    id: Text | None = None                   # default: kind + index
    velocity: tuple[ObstacleSpeed, ObstacleSpeed] = (0.0, 0.0)
    z_min: Down | None = None                # default: unbounded
    z_max: Down | None = None


class CylinderTable(_ObstacleTable):
    kind: Literal["cylinder"]
    center: tuple[North, North]
    radius: ObstacleRadius


class PrismTable(_ObstacleTable):
    kind: Literal["prism"]
    vertices: list[tuple[North, North]]


ObstacleTable = Annotated[CylinderTable | PrismTable, Field(discriminator="kind")]


class ObstacleFieldTable(Table):
    """Seeded random static cylinders (the ``forest``): see scenario.random_cylinders."""

    count: Annotated[int, Field(strict=True, ge=0)]
    x_range: Vec2
    y_range: Vec2
    radius_range: Vec2
    min_gap: NonNegative = 0.0
    keep_clear: list[tuple[Number, Number, Number]] = Field(   # discs [x, y, r]
        default_factory=lambda: [(0.0, 0.0, 0.0)])


class PlantTable(Table):
    actuator_tau: NonNegative = PlantConfig.actuator_tau
    position_noise: NonNegative = PlantConfig.position_noise
    velocity_noise: NonNegative = PlantConfig.velocity_noise
    substeps: Count = PlantConfig.substeps
    response: Text = PlantConfig.response


class ScenarioFile(Table):
    description: Text
    duration_s: NonNegative
    goal_tolerance_m: NonNegative = 0.5
    seed: Integer = 0
    mpc: MPCTable = MPCTable()
    formation: FormationTable
    reference: ReferenceTable
    initial: InitialTable = InitialTable()
    obstacles: list[ObstacleTable] = Field(default_factory=list)
    obstacle_field: ObstacleFieldTable | None = None
    plant: PlantTable = PlantTable()
