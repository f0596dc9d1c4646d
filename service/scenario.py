"""Scenario files (TOML) parsed once into a typed, frozen :class:`Scenario`.

A scenario is found by name (``case1`` -> ``service/scenarios/case1.toml``, shipped inside the
package) or by a path to a user's own file. Every key is checked: an unknown key or a bad value
raises :class:`ScenarioError` naming the file, the key and the value. The file format is
documented by the shipped scenarios; in short::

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
import difflib
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from service.config import TYPO_CUTOFF, toml_error_message, unknown_key_hint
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


def unknown_key_error(
    source: str, prefix: str, key: str, value: Any, known: Any
) -> ScenarioError:
    """An unknown key, named with the closest known one (a typo is the usual cause)."""
    full = f"{prefix}.{key}" if prefix else key
    return ScenarioError(
        source, full, value, "unknown key",
        message=f"{source}: unknown key {key!r} {_table_label(prefix)} "
        f"({unknown_key_hint(key, known)})",
    )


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


class _Table:
    """A TOML table whose keys are consumed by type-checked getters; leftovers are errors."""

    def __init__(self, source: str, prefix: str, data: Any) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(source, prefix or "<root>", data, "must be a table")
        self.source, self.prefix, self.data = source, prefix, dict(data)
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, reason: str) -> ScenarioError:
        return ScenarioError(self.source, self.key(name), self.data.get(name), reason)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self._used.add(name)
        if name not in self.data:
            if default is ...:
                # A required key that is missing next to an unknown one is usually a typo of it.
                unused = [k for k in self.data if k not in self._used]
                close = difflib.get_close_matches(name, unused, n=1, cutoff=TYPO_CUTOFF)
                if close:
                    typo = close[0]
                    raise ScenarioError(
                        self.source, self.key(typo), self.data[typo], "unknown key",
                        message=f"{self.source}: unknown key {typo!r} "
                        f"{_table_label(self.prefix)} (did you mean {name!r}?)",
                    )
                raise ScenarioError(self.source, self.key(name), None, "missing required key")
            return default
        return self.data[name]

    def number(self, name: str, default: Any = ..., *, minimum: float | None = None) -> float:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise self.error(name, "must be a finite number")
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be >= {minimum}")
        return float(value)

    def integer(self, name: str, default: Any = ..., *, minimum: int | None = None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, "must be an integer")
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be >= {minimum}")
        return value

    def string(self, name: str, default: Any = ..., *, choices: tuple[str, ...] = ()) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise self.error(name, "must be a string")
        if choices and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}")
        return value

    def array(
        self, name: str, width: int | None, default: Any = ..., *, finite: bool = True
    ) -> np.ndarray:
        value = self.raw(name, default)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(name, "must be an array of numbers") from None
        if width is not None and (arr.ndim != 2 or arr.shape[1] != width):
            raise self.error(name, f"must be a list of [{', '.join(['number'] * width)}]")
        if np.any(np.isnan(arr)) or (finite and not np.all(np.isfinite(arr))):
            raise self.error(name, "must contain finite numbers")
        return arr

    def vector(
        self, name: str, size: int, default: Any = ..., *, finite: bool = True
    ) -> tuple[float, ...]:
        arr = self.array(name, None, default, finite=finite)
        if arr.shape != (size,):
            raise self.error(name, f"must be a list of {size} numbers")
        return tuple(float(v) for v in arr)

    def table(self, name: str) -> _Table:
        return _Table(self.source, self.key(name), self.raw(name, {}))

    def done(self) -> None:
        unknown = sorted(set(self.data) - self._used)
        if unknown:
            key = unknown[0]
            raise unknown_key_error(self.source, self.prefix, key, self.data[key], self._used)


def _dataclass_from(table: _Table, cls: type, name: str) -> Any:
    """A frozen config dataclass from a table whose keys are its field names."""
    kwargs: dict[str, Any] = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table.data:
        if key not in fields:
            raise unknown_key_error(table.source, table.prefix, key, table.data[key], fields)
        default = getattr(cls(), key)
        annotation = fields[key].type
        kind = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
        if isinstance(default, tuple):
            kwargs[key] = table.vector(key, len(default), finite=False)
        elif isinstance(default, bool):
            if not isinstance(table.raw(key), bool):
                raise table.error(key, "must be true or false")
            kwargs[key] = table.raw(key)
        elif "float" in kind or isinstance(default, float):
            kwargs[key] = table.number(key)
        elif isinstance(default, int):
            kwargs[key] = table.integer(key)
        else:
            kwargs[key] = table.string(key)
    try:
        return cls(**kwargs)
    except (MPCError, ValueError, TypeError) as err:
        raise ScenarioError(table.source, table.prefix or name, kwargs, str(err)) from None


def _mpc_parts(table: _Table) -> dict[str, Any]:
    """MPCConfig keyword arguments from an [mpc]-like table (scalars plus the three sub-tables),
    holding only the keys the table sets."""
    nested = {"limits": Limits, "weights": Weights, "avoidance_params": AvoidanceParams}
    parts: dict[str, Any] = {}
    for key, cls in nested.items():
        if key in table.data:
            sub = _Table(table.source, table.key(key), table.data[key])
            parts[key] = (cls, sub)
    flat = {k: v for k, v in table.data.items() if k not in nested}
    base = _dataclass_from(_Table(table.source, table.prefix, flat), _MPCFlat, table.prefix)
    parts.update({k: getattr(base, k) for k in flat})
    return parts


def _mpc_config(table: _Table, overrides: Mapping[str, Any]) -> MPCConfig:
    """[mpc], then [mpc.tuning.<method>] for the method finally chosen, then the overrides.

    ``tuning`` holds per-method settings (the penalty methods need their own weights, paper
    Sec. IV), e.g. ``[mpc.tuning.penalty-linear.avoidance_params] penalty_weight = 15.0``; they
    are merged field by field over the common ones.
    """
    from service.mpc import AVOIDANCE_METHODS

    data = dict(table.data)
    tuning = data.pop("tuning", {})
    if not isinstance(tuning, dict):
        raise ScenarioError(table.source, table.key("tuning"), tuning, "must be a table")
    for method in tuning:
        if method not in AVOIDANCE_METHODS:
            raise ScenarioError(table.source, table.key(f"tuning.{method}"), tuning[method],
                                f"unknown avoidance method (known: {', '.join(AVOIDANCE_METHODS)})")
    common = _mpc_parts(_Table(table.source, table.prefix, data))
    method = overrides.get("avoidance") or common.get("avoidance") or MPCConfig.avoidance
    specific: dict[str, Any] = {}
    if method in tuning:
        specific = _mpc_parts(_Table(table.source, table.key(f"tuning.{method}"), tuning[method]))
    kwargs: dict[str, Any] = {}
    for key in {*common, *specific}:
        a, b = common.get(key), specific.get(key)
        if isinstance(a, tuple) or isinstance(b, tuple):  # a sub-table: merge field by field
            if isinstance(b, tuple):
                _dataclass_from(b[1], b[0], b[1].prefix)  # its own errors name its own keys
            cls, sub = a if isinstance(a, tuple) else b
            merged = dict(a[1].data) if isinstance(a, tuple) else {}
            merged.update(b[1].data if isinstance(b, tuple) else {})
            kwargs[key] = _dataclass_from(_Table(sub.source, sub.prefix, merged), cls, sub.prefix)
        else:
            kwargs[key] = b if key in specific else a
    kwargs.update(overrides)
    try:
        return MPCConfig(**kwargs)
    except (MPCError, ValueError, TypeError) as err:
        shown = {k: v for k, v in kwargs.items() if not dataclasses.is_dataclass(v)}
        raise ScenarioError(table.source, table.prefix, shown, str(err)) from None


@dataclass(frozen=True)
class _MPCFlat:
    """The scalar MPCConfig fields, with MPCConfig's own defaults (types drive the parsing)."""

    dt: float = MPCConfig.dt
    horizon: int = MPCConfig.horizon
    control_horizon: int = MPCConfig.control_horizon
    formation: str = MPCConfig.formation
    avoidance: str = MPCConfig.avoidance
    max_iter: int = MPCConfig.max_iter


def formation_offsets(table: _Table) -> np.ndarray:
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
    shape = table.string("shape", choices=("polygon", "grid", "offsets"))
    if shape == "offsets":
        offsets = table.array("offsets", 3)
    elif shape == "polygon":
        count = table.integer("count", minimum=1)
        radius = table.number("radius", minimum=0.0)
        angle = np.deg2rad(table.number("angle_deg", 0.0)) + 2 * np.pi * np.arange(count) / count
        offsets = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(count)], 1)
    else:
        rows, cols = table.integer("rows", minimum=1), table.integer("cols", minimum=1)
        spacing = table.number("spacing", minimum=0.0)
        r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
        north = (r.ravel() - (rows - 1) / 2) * spacing
        east = (c.ravel() - (cols - 1) / 2) * spacing
        offsets = np.stack([north, east, np.zeros(rows * cols)], 1)
    if offsets.shape[0] < 1:
        raise table.error("shape", "needs at least one drone")
    return offsets


def random_cylinders(table: _Table, rng: np.random.Generator) -> list[Obstacle]:
    """A seeded random field of static vertical cylinders (the ``forest`` scenario).

    ``count`` cylinders with radii uniform in ``radius_range``, centres uniform in ``x_range`` x
    ``y_range``, kept at least ``min_gap`` apart surface to surface (so a gap wide enough for a
    drone always exists between two trees) and outside the ``keep_clear`` discs [x, y, r].
    Rejection sampling; fewer than ``count`` fit -> error.
    """
    count = table.integer("count", minimum=0)
    x_range = table.vector("x_range", 2)
    y_range = table.vector("y_range", 2)
    radius_range = table.vector("radius_range", 2)
    min_gap = table.number("min_gap", 0.0, minimum=0.0)
    keep_clear = table.array("keep_clear", 3, [[0.0, 0.0, 0.0]])
    placed: list[tuple[float, float, float]] = []
    for _ in range(200 * max(count, 1)):
        if len(placed) == count:
            break
        x, y = rng.uniform(*x_range), rng.uniform(*y_range)
        r = rng.uniform(*radius_range)
        if any(np.hypot(x - cx, y - cy) < r + cr for cx, cy, cr in keep_clear):
            continue
        if any(np.hypot(x - px, y - py) < r + pr + min_gap for px, py, pr in placed):
            continue
        placed.append((x, y, r))
    if len(placed) < count:
        raise table.error("count", f"only {len(placed)} cylinders fit with min_gap = {min_gap}")
    return [Cylinder(id=f"tree{i}", center=(x, y), radius=r) for i, (x, y, r) in enumerate(placed)]


def _reference(table: _Table) -> Reference:
    kind = table.string("kind", choices=("waypoints", "gaussian", "static"))
    try:
        if kind == "static":
            return WaypointReference(table.array("position", None).reshape(1, 3))
        if kind == "waypoints":
            speeds: Any = (
                table.number("speed") if table.has("speed") else table.array("speeds", None)
            )
            ref: Reference = WaypointReference(
                table.array("waypoints", 3),
                speeds,
                start_time=table.number("start_time", 0.0, minimum=0.0),
                accel=table.number("accel", 1.0),
            )
        else:
            ref = GaussianReference(
                **{k: table.number(k) for k in ("x_start", "x_end", "amplitude", "x_center")},
                sigma=table.number("sigma"),
                speed=table.number("speed"),
                altitude=table.number("altitude", 10.0),
                y0=table.number("y0", 0.0),
                start_time=table.number("start_time", 0.0, minimum=0.0),
                accel=table.number("accel", 1.0),
            )
    except ReferenceError as err:
        raise ScenarioError(table.source, table.prefix, table.data, str(err)) from None
    return ref


def _formation(table: _Table) -> FormationSpec:
    offsets = formation_offsets(table)
    edges = None
    if table.has("edges"):
        raw = table.array("edges", 2)
        if np.any(raw != np.round(raw)) or np.any(raw < 0) or np.any(raw >= len(offsets)):
            raise table.error("edges", f"must be pairs of drone indices 0..{len(offsets) - 1}")
        edges = tuple((int(a), int(b)) for a, b in raw)
    try:
        return FormationSpec(offsets=offsets, edges=edges)
    except (MPCError, ValueError) as err:
        raise ScenarioError(table.source, table.prefix, table.data, str(err)) from None


def _initial_states(
    table: _Table, spec: FormationSpec, ref: Reference, rng: np.random.Generator
) -> np.ndarray:
    n = spec.offsets.shape[0]
    pos0, _ = ref.sample(np.array([0.0]))
    if table.has("positions"):
        positions = table.array("positions", 3)
    elif table.has("shape"):
        positions = pos0 + formation_offsets(table)
    else:
        # On the formation as it is oriented once the reference moves (at t = 0 it is at rest and
        # its heading undefined).
        probe = np.array([min(ref.duration, 1.0)])
        _, v_probe = ref.sample(probe)
        positions = desired_states(spec, pos0, v_probe)[0, :, :3]
    jitter = table.number("jitter_m", 0.0, minimum=0.0)
    table.done()
    if positions.shape != (n, 3):
        raise ScenarioError(
            table.source, table.prefix, positions.shape, f"needs one position per drone ({n})"
        )
    positions = positions + rng.uniform(-jitter, jitter, positions.shape)
    return np.concatenate([positions, np.zeros((n, 3))], axis=1)


def _obstacles(source: str, items: Any) -> list[Obstacle]:
    if not isinstance(items, list):
        raise ScenarioError(source, "obstacles", items, "must be an array of tables [[obstacles]]")
    out: list[Obstacle] = []
    for index, item in enumerate(items):
        table = _Table(source, f"obstacles[{index}]", item)
        kind = table.string("kind", choices=("cylinder", "prism"))
        common = {
            "id": table.string("id", f"{kind}{index}"),
            "velocity": table.vector("velocity", 2, [0.0, 0.0]),
            "z_min": table.number("z_min", -np.inf) if table.has("z_min") else -np.inf,
            "z_max": table.number("z_max", np.inf) if table.has("z_max") else np.inf,
        }
        try:
            if kind == "cylinder":
                obstacle: Obstacle = Cylinder(
                    center=table.vector("center", 2),
                    radius=table.number("radius", minimum=0.0),
                    **common,
                )
            else:
                vertices = table.array("vertices", 2)
                obstacle = Prism(vertices=tuple(tuple(map(float, v)) for v in vertices), **common)
        except (MPCError, ValueError) as err:
            raise ScenarioError(source, table.prefix, item, str(err)) from None
        table.done()
        out.append(obstacle)
    return out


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
    root = _Table(source, "", data)
    seed = root.integer("seed", 0)
    if "seed" in overrides:
        seed = int(overrides["seed"])
    rng = np.random.default_rng(seed)
    mpc_overrides = {k: v for k, v in overrides.items() if k in _MPC_OVERRIDES}
    mpc = _mpc_config(root.table("mpc"), mpc_overrides)
    formation_table = root.table("formation")
    formation = _formation(formation_table)
    formation_table.done()
    reference_table = root.table("reference")
    reference = _reference(reference_table)
    reference_table.done()
    initial = _initial_states(root.table("initial"), formation, reference, rng)
    obstacles = _obstacles(source, root.raw("obstacles", []))
    if root.has("obstacle_field"):
        field_table = root.table("obstacle_field")
        obstacles += random_cylinders(field_table, np.random.default_rng(seed + 1))
        field_table.done()
    plant_table = root.table("plant")
    plant = _dataclass_from(plant_table, PlantConfig, "plant")
    values = {
        "description": root.string("description"),
        "duration_s": root.number("duration_s", minimum=0.0),
        "goal_tolerance_m": root.number("goal_tolerance_m", 0.5, minimum=0.0),
        "plant": plant,
    }
    root.done()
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
