"""Scenario files (TOML) parsed once into a typed, frozen :class:`Scenario`.

A scenario is found by name (``case1`` -> ``service/scenarios/case1.toml``, shipped inside the
package) or by a path to a user's own file. Every key is checked: an unknown key or a bad value
raises :class:`ScenarioError` naming the file, the key (a dotted path) and the value. The file
is validated once against the pydantic models of service/scenario_file.py (the format, key by
key); the shipped scenarios show it in use. In short::

    description = "..."            # required
    duration_s = 40.0              # simulated time
    goal_tolerance_m = 0.5
    seed = 0
    [mpc]                          # MPCConfig fields; also [mpc.limits], [mpc.weights],
                                   # [mpc.avoidance_params]
    [formation]                    # shape = "polygon" | "grid" | "offsets"; edges for consensus
    [reference]                    # kind = "waypoints" | "gaussian" | "static"
    [initial]                      # optional; default: at rest on the formation at t = 0
    [[obstacles]]                  # kind = "cylinder" | "prism"
    [obstacle_field]               # optional seeded random cylinders (the forest)
    [plant]                        # PlantConfig fields; response = "px4" | "ardupilot" | "ideal"
                                   # flies the stub's measured autopilot response (default "lag")

Overrides: ``load_scenario("case2", avoidance="explicit", formation="consensus", horizon=30)``
(any MPCConfig field, or a Scenario field such as ``duration_s``), or ``dataclasses.replace``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from service.mpc import (
    AvoidanceParams,
    Cylinder,
    FormationSpec,
    Limits,
    MPCConfig,
    MPCError,
    Prism,
    Weights,
    desired_states,
)
from service.reference import GaussianReference, Reference, ReferenceError, WaypointReference
from service.scenario_file import (
    SHAPE_KEYS,
    CylinderTable,
    GaussianReferenceTable,
    GridShape,
    InitialTable,
    MPCTable,
    ObstacleFieldTable,
    ObstacleTable,
    OffsetsShape,
    PolygonShape,
    ScenarioFile,
    Shape,
    StaticReferenceTable,
)
from service.schema import describe, toml_error_message
from service.simulation.plant import PlantConfig

__all__ = ["Scenario", "ScenarioError", "load_scenario", "scenario_names"]

Obstacle = Cylinder | Prism


class ScenarioError(ValueError):
    """A scenario file or override is invalid; names the file, the key and the value."""

    def __init__(
        self, source: str, key: str, value: Any, reason: str, *, message: str | None = None
    ) -> None:
        self.source, self.key, self.value, self.reason = source, key, value, reason
        super().__init__(message or f"{source}: {key} = {value!r}: {reason}")


def _table_label(prefix: str) -> str:
    return f"in [{prefix}]" if prefix else "at the top level"


def _join(prefix: str, key: str) -> str:
    if not prefix or not key:
        return prefix or key
    return f"{prefix}{key}" if key.startswith("[") else f"{prefix}.{key}"


def _invalid(source: str, exc: ValidationError, data: Any, prefix: str = "") -> ScenarioError:
    """The first validation error, named by file, dotted key and value."""
    d = describe(exc, data)
    key = _join(prefix, d.key)
    if d.unknown:
        table = _join(prefix, d.table)
        name = key[len(table) + 1:] if table else key
        return ScenarioError(source, key, d.value, "unknown key",
                             message=f"{source}: unknown key {name!r} {_table_label(table)} "
                             f"({d.why})")
    return ScenarioError(source, key or "<root>", d.value, d.why)


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    mpc: MPCConfig
    formation: FormationSpec
    reference: Reference
    initial_states: np.ndarray  # (N, 6)
    obstacles: tuple[Obstacle, ...]
    duration_s: float
    goal_tolerance_m: float
    seed: int
    plant: PlantConfig

    @property
    def n_drones(self) -> int:
        return int(self.initial_states.shape[0])


_SHIPPED = resources.files("service") / "scenarios"


def scenario_names() -> list[str]:
    """Names of the scenarios shipped with the package, sorted."""
    return sorted(p.name[: -len(".toml")] for p in _SHIPPED.iterdir() if p.name.endswith(".toml"))


# ---------------------------------------------------------------------------------------- mpc

# Rejection sampling of the obstacle field gives up after this many tries per cylinder: a field
# that does not fit by then is too dense for its min_gap (the error says how many fitted).
PLACEMENT_TRIES_PER_CYLINDER = 200

_SUBTABLES: dict[str, type] = {"limits": Limits, "weights": Weights,
                               "avoidance_params": AvoidanceParams}


def _mpc_config(source: str, table: MPCTable, overrides: Mapping[str, Any]) -> MPCConfig:
    """[mpc], then [mpc.tuning.<method>] for the method finally chosen, then the overrides.

    ``tuning`` holds per-method settings (the penalty methods need their own weights, paper
    Sec. IV), e.g. ``[mpc.tuning.penalty-linear.avoidance_params] penalty_weight = 15.0``; they
    are merged field by field over the common ones.
    """
    from service.mpc import AVOIDANCE_METHODS

    for method, settings in table.tuning.items():
        if method not in AVOIDANCE_METHODS:
            raise ScenarioError(source, f"mpc.tuning.{method}", settings.given(),
                                f"unknown avoidance method (known: {', '.join(AVOIDANCE_METHODS)})")
    common = table.given()
    common.pop("tuning", None)
    if common.get("avoidance", MPCConfig.avoidance) not in AVOIDANCE_METHODS:
        raise ScenarioError(source, "mpc.avoidance", common["avoidance"],
                            f"unknown avoidance method (known: {', '.join(AVOIDANCE_METHODS)})")
    method = overrides.get("avoidance") or common.get("avoidance") or MPCConfig.avoidance
    specific = table.tuning[method].given() if method in table.tuning else {}
    kwargs: dict[str, Any] = {**common, **specific}
    for key, cls in _SUBTABLES.items():
        if key in common or key in specific:
            merged = {**common.get(key, {}), **specific.get(key, {})}
            try:
                kwargs[key] = cls(**merged)
            except (MPCError, ValueError, TypeError) as err:
                raise ScenarioError(source, f"mpc.{key}", merged, str(err)) from None
    kwargs.update(overrides)
    try:
        return MPCConfig(**kwargs)
    except (MPCError, ValueError, TypeError) as err:
        shown = {k: v for k, v in kwargs.items() if not dataclasses.is_dataclass(v)}
        raise ScenarioError(source, "mpc", shown, str(err)) from None


# ---------------------------------------------------------------------------------- formation

def formation_offsets(shape: PolygonShape | GridShape | OffsetsShape) -> np.ndarray:
    """Offsets (N, 3) from a shape description: polygon, grid or explicit offsets.

    Offsets are in the formation's body frame (x forward along the reference velocity, y right,
    z down; Eq. 3 rotates them, see ``service.mpc.formation``); for a static reference the body
    frame is the NED frame.

    * ``shape = "polygon"``: ``count`` drones on a horizontal circle of ``radius`` about the
      reference point, the first at ``angle_deg`` from the forward axis towards the right (a
      square at 45 degrees is ``count = 4, angle_deg = 45``, paper Sec. IV).
    * ``shape = "grid"``: ``rows`` x ``cols`` drones ``spacing`` apart, centred on the point.
    * ``shape = "offsets"``: an explicit ``offsets`` list of [forward, right, down].
    """
    if isinstance(shape, OffsetsShape):
        return np.asarray(shape.offsets, dtype=float)
    if isinstance(shape, PolygonShape):
        count, radius = shape.count, shape.radius
        angle = np.deg2rad(shape.angle_deg) + 2 * np.pi * np.arange(count) / count
        return np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(count)], 1)
    rows, cols, spacing = shape.rows, shape.cols, shape.spacing
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    north = (r.ravel() - (rows - 1) / 2) * spacing
    east = (c.ravel() - (cols - 1) / 2) * spacing
    return np.stack([north, east, np.zeros(rows * cols)], 1)


def _formation(source: str, table: PolygonShape | GridShape | OffsetsShape,
               raw: Any) -> FormationSpec:
    offsets = formation_offsets(table)
    edges = None
    given = getattr(table, "edges", None)
    if given is not None:
        if any(not 0 <= i < len(offsets) for pair in given for i in pair):
            raise ScenarioError(source, "formation.edges", [list(e) for e in given],
                                f"must be pairs of drone indices 0..{len(offsets) - 1}")
        edges = tuple((int(a), int(b)) for a, b in given)
    try:
        return FormationSpec(offsets=offsets, edges=edges)
    except (MPCError, ValueError) as err:
        raise ScenarioError(source, "formation", raw, str(err)) from None


_SHAPE: TypeAdapter[PolygonShape | GridShape | OffsetsShape] = TypeAdapter(Shape)


def _initial_states(source: str, table: InitialTable, raw: Any, spec: FormationSpec,
                    ref: Reference, rng: np.random.Generator) -> np.ndarray:
    n = spec.offsets.shape[0]
    pos0, _ = ref.sample(np.array([0.0]))
    if table.positions is not None:
        if table.shape is not None:
            raise ScenarioError(source, "initial.shape", table.shape,
                                "give either positions or a shape, not both")
        positions = np.asarray(table.positions, dtype=float)
    elif table.shape is not None:
        shape_keys = {k: v for k, v in raw.items() if k not in ("positions", "jitter_m")}
        try:
            shape = _SHAPE.validate_python(shape_keys)
        except ValidationError as exc:
            raise _invalid(source, exc, shape_keys, "initial") from None
        positions = pos0 + formation_offsets(shape)
    else:
        given = [k for k in SHAPE_KEYS if k in raw]
        if given:
            raise ScenarioError(source, f"initial.{given[0]}", raw[given[0]],
                                "needs a shape (polygon, grid or offsets)")
        # On the formation as it is oriented once the reference moves (at t = 0 it is at rest and
        # its heading undefined).
        probe = np.array([min(ref.duration, 1.0)])
        _, v_probe = ref.sample(probe)
        positions = desired_states(spec, pos0, v_probe)[0, :, :3]
    if positions.shape != (n, 3):
        raise ScenarioError(source, "initial", positions.shape,
                            f"needs one position per drone ({n})")
    jitter = table.jitter_m
    positions = positions + rng.uniform(-jitter, jitter, positions.shape)
    return np.concatenate([positions, np.zeros((n, 3))], axis=1)


# ---------------------------------------------------------------------- reference, obstacles

def _reference(source: str, table: Any, raw: Any) -> Reference:
    try:
        if isinstance(table, StaticReferenceTable):
            return WaypointReference(np.asarray([table.position], dtype=float))
        if isinstance(table, GaussianReferenceTable):
            return GaussianReference(
                x_start=table.x_start, x_end=table.x_end, amplitude=table.amplitude,
                x_center=table.x_center, sigma=table.sigma, speed=table.speed,
                altitude=table.altitude, y0=table.y0, start_time=table.start_time,
                accel=table.accel)
        if table.speed is not None:
            speeds: Any = table.speed
        elif table.speeds is not None:
            speeds = np.asarray(table.speeds, dtype=float)
        else:
            raise ScenarioError(source, "reference.speed", None,
                                "missing required key (or speeds, one per leg)")
        return WaypointReference(np.asarray(table.waypoints, dtype=float), speeds,
                                 start_time=table.start_time, accel=table.accel)
    except ReferenceError as err:
        raise ScenarioError(source, "reference", raw, str(err)) from None


def _obstacles(source: str, tables: list[ObstacleTable], raw: Any) -> list[Obstacle]:
    out: list[Obstacle] = []
    for index, table in enumerate(tables):
        common = {
            "id": table.id if table.id is not None else f"{table.kind}{index}",
            "velocity": tuple(table.velocity),
            "z_min": -np.inf if table.z_min is None else table.z_min,
            "z_max": np.inf if table.z_max is None else table.z_max,
        }
        try:
            if isinstance(table, CylinderTable):
                obstacle: Obstacle = Cylinder(center=tuple(table.center), radius=table.radius,
                                              **common)
            else:
                obstacle = Prism(vertices=tuple(tuple(v) for v in table.vertices), **common)
        except (MPCError, ValueError) as err:
            raise ScenarioError(source, f"obstacles[{index}]", raw[index], str(err)) from None
        out.append(obstacle)
    return out


def random_cylinders(source: str, table: ObstacleFieldTable,
                     rng: np.random.Generator) -> list[Obstacle]:
    """A seeded random field of static vertical cylinders (the ``forest`` scenario).

    ``count`` cylinders with radii uniform in ``radius_range``, centres uniform in ``x_range`` x
    ``y_range``, kept at least ``min_gap`` apart surface to surface (so a gap wide enough for a
    drone always exists between two trees) and outside the ``keep_clear`` discs [x, y, r].
    Rejection sampling; fewer than ``count`` fit -> error.
    """
    count, min_gap = table.count, table.min_gap
    placed: list[tuple[float, float, float]] = []
    for _ in range(PLACEMENT_TRIES_PER_CYLINDER * max(count, 1)):
        if len(placed) == count:
            break
        x, y = rng.uniform(*table.x_range), rng.uniform(*table.y_range)
        r = rng.uniform(*table.radius_range)
        if any(np.hypot(x - cx, y - cy) < r + cr for cx, cy, cr in table.keep_clear):
            continue
        if any(np.hypot(x - px, y - py) < r + pr + min_gap for px, py, pr in placed):
            continue
        placed.append((x, y, r))
    if len(placed) < count:
        raise ScenarioError(source, "obstacle_field.count", count,
                            f"only {len(placed)} cylinders fit with min_gap = {min_gap}")
    return [Cylinder(id=f"tree{i}", center=(x, y), radius=r) for i, (x, y, r) in enumerate(placed)]


# ------------------------------------------------------------------------------------ loading

def _resolve(name_or_path: str | Path) -> tuple[str, str, str]:
    """(scenario name, source label for errors, TOML text)."""
    path = Path(name_or_path)
    if isinstance(name_or_path, Path) or path.suffix == ".toml" or len(path.parts) > 1:
        try:
            return path.stem, str(path), path.read_text(encoding="utf-8")
        except OSError as err:
            why = err.strerror or str(err)
            raise ScenarioError(str(path), "<file>", str(path), why,
                                message=f"{path}: cannot read the scenario file ({why})") from None
    names = scenario_names()
    if str(name_or_path) not in names:
        known = ", ".join(names)
        raise ScenarioError(
            "<scenarios>", "name", str(name_or_path), f"unknown scenario (known: {known})"
        )
    resource = _SHIPPED / f"{name_or_path}.toml"
    return str(name_or_path), f"service/scenarios/{name_or_path}.toml", resource.read_text("utf-8")


_SCENARIO_OVERRIDES = ("description", "duration_s", "goal_tolerance_m", "seed", "plant")
_MPC_OVERRIDES = tuple(f.name for f in dataclasses.fields(MPCConfig))


def load_scenario(name_or_path: str | Path, **overrides: Any) -> Scenario:
    """Load a shipped scenario by name or a user's TOML file by path, then apply ``overrides``.

    ``overrides`` may name any MPCConfig field (``avoidance``, ``formation``, ``horizon``,
    ``control_horizon``, ``dt``, ``limits``, ...) or a Scenario field (``duration_s``, ``seed``,
    ``goal_tolerance_m``, ``description``, ``plant``); ``None`` values are ignored so CLI flags
    can be passed through unchanged.
    """
    name, source, text = _resolve(name_or_path)
    overrides = {k: v for k, v in overrides.items() if v is not None}
    for key, value in overrides.items():
        if key not in _MPC_OVERRIDES and key not in _SCENARIO_OVERRIDES:
            known = ", ".join((*_MPC_OVERRIDES, *_SCENARIO_OVERRIDES))
            raise ScenarioError("<overrides>", key, value, f"unknown override (known: {known})")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(
            source, "<toml>", None, str(err), message=toml_error_message(source, err)
        ) from None
    try:
        doc = ScenarioFile.model_validate(data)
    except ValidationError as exc:
        raise _invalid(source, exc, data) from None
    seed = int(overrides["seed"]) if "seed" in overrides else doc.seed
    rng = np.random.default_rng(seed)
    mpc_overrides = {k: v for k, v in overrides.items() if k in _MPC_OVERRIDES}
    mpc = _mpc_config(source, doc.mpc, mpc_overrides)
    formation = _formation(source, doc.formation, data["formation"])
    reference = _reference(source, doc.reference, data["reference"])
    initial = _initial_states(source, doc.initial, data.get("initial", {}), formation,
                              reference, rng)
    obstacles = _obstacles(source, doc.obstacles, data.get("obstacles", []))
    if doc.obstacle_field is not None:
        obstacles += random_cylinders(source, doc.obstacle_field,
                                      np.random.default_rng(seed + 1))
    try:
        plant = PlantConfig(**doc.plant.given())
    except ValueError as err:
        raise ScenarioError(source, "plant", data.get("plant"), str(err)) from None
    values: dict[str, Any] = {"description": doc.description, "duration_s": doc.duration_s,
                              "goal_tolerance_m": doc.goal_tolerance_m, "plant": plant}
    values.update({k: v for k, v in overrides.items() if k in _SCENARIO_OVERRIDES and k != "seed"})
    if not isinstance(values["plant"], PlantConfig):
        raise ScenarioError("<overrides>", "plant", values["plant"], "must be a PlantConfig")
    return Scenario(
        name=name,
        description=str(values["description"]),
        mpc=mpc,
        formation=formation,
        reference=reference,
        initial_states=initial,
        obstacles=tuple(obstacles),
        duration_s=float(values["duration_s"]),
        goal_tolerance_m=float(values["goal_tolerance_m"]),
        seed=seed,
        plant=values["plant"],
    )
