"""Service configuration: parsed once at the edge (CLI flags + optional TOML) into frozen objects.

Every error names the offending key and value, so an operator can fix a config file without
reading the code. Keys in a TOML file are the field names of :class:`ServiceConfig` (top level, or
under a ``[service]`` table); CLI flags override file values.
"""

from __future__ import annotations

import difflib
import ipaddress
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, get_args

AutopilotChoice = Literal["px4", "ardupilot", "mixed"]
FormationChoice = Literal["virtual", "consensus"]
ControllerChoice = Literal["centralized", "distributed"]
EngineChoice = Literal["local", "process", "ray"]


class ServiceConfigError(ValueError):
    """A configuration key has an invalid value (the message names both)."""

    def __init__(self, key: str, value: object, why: str, *, message: str | None = None) -> None:
        super().__init__(message or f"config key {key!r} = {value!r}: {why}")
        self.key = key
        self.value = value
        self.why = why


TYPO_CUTOFF = 0.6
_TOML_POSITION = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def unknown_key_hint(key: str, known: Any) -> str:
    """``did you mean 'x'?`` for the closest known key (difflib), else the list of known ones."""
    names = sorted(known)
    close = difflib.get_close_matches(key, names, n=1, cutoff=TYPO_CUTOFF)
    return f"did you mean {close[0]!r}?" if close else f"known: {', '.join(names)}"


def toml_error_message(source: str, err: tomllib.TOMLDecodeError) -> str:
    """``FILE, line L, column C: invalid TOML: why`` from tomllib's message."""
    text = str(err)
    m = _TOML_POSITION.search(text)
    if m is None:
        return f"{source}: invalid TOML: {text}"
    why = _TOML_POSITION.sub("", text)
    return f"{source}, line {m.group(1)}, column {m.group(2)}: invalid TOML: {why}"


def _positive(key: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ServiceConfigError(key, value, "must be a finite number > 0")


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``formation-gcs serve`` needs, validated in ``__post_init__``."""

    host: str = "127.0.0.1"
    port: int = 8000
    tick_hz: float = 10.0
    time_scale: float = 1.0          # simulated s per wall s (stubs and loop sped up alike)
    deadline_fraction: float = 0.8   # solve deadline as a fraction of the tick period
    token: str | None = None
    cors_origins: tuple[str, ...] = ()
    record_dir: Path = Path("recordings")
    record: bool = True
    scenario: str | None = None      # name or TOML path: mission, formation, obstacles, MPC
    mission: Path | None = None      # QGroundControl .plan: its waypoints replace the mission
    avoidance: str | None = None     # overrides the scenario's avoidance method
    formation: FormationChoice | None = None
    controller: ControllerChoice = "centralized"   # one fleet MPC, or one QP per vehicle
    engine: EngineChoice = "local"   # distributed: where the vehicle QPs run (service/engines.py)
    workers: int = 2                 # distributed process / ray engine: workers
    ray_address: str | None = None   # ray engine: cluster to join; None: a local Ray instance
    links: tuple[str, ...] = ()      # mavlink_bridge link URLs (--connect)
    stub: int = 0                    # start this many stub vehicles (0 = none)
    autopilot: AutopilotChoice = "px4"
    stub_base_port: int = 14540      # PX4 SITL layout: vehicle i on UDP base + i
    origin: tuple[float, float, float] | None = None
    heartbeat_timeout_s: float = 3.0
    ready_timeout_s: float = 60.0    # waiting for vehicles to report a valid position (simulated s)
    arm_timeout_s: float = 30.0      # arming retried while refused, within this (simulated s)
    takeoff_timeout_s: float = 60.0
    altitude_m: float = 5.0          # default formation altitude when a mission does not say
    climb_speed: float = 1.5         # m/s, PX4 climb flown by the controller
    goal_tolerance_m: float = 1.0
    settle_timeout_s: float = 15.0   # after the reference ends, wait this long for the fleet
    safety_separation_m: float | None = None   # None: 2 * r_drone
    # Mission policies (docs/service.md, "Mission lifecycle"):
    reengage: bool = True            # re-engage a vehicle back in reach while flying
    min_vehicles: int = 2            # fewest vehicles a mission flies with (capped at the fleet)
    join_speed: float = 1.0          # m/s speed limit while joining / spreading to land
    land_descent_speed: float = 0.5  # m/s descent of the fleet under the controller
    land_handover_m: float = 1.0     # height above ground where the autopilots take the landing
    vehicle_model: bool = True       # invert each vehicle's identified gain and drag
                                     # (service/control/identification.py); False: send as planned
    delay_compensation: bool = True  # predict each fix over its link delay before solving
    state_estimation: bool = True    # velocity from the fixes' motion, not as reported
                                     # (service/control/estimation.py)
    vehicles: tuple[int, ...] | None = None    # the pinned fleet (system ids); None: all admitted
    signing_key_file: Path | None = None       # MAVLink 2 signing key (mavlink_bridge.signing)
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ServiceConfigError("port", self.port, "must be an integer in 0..65535")
        if not isinstance(self.stub_base_port, int) or not 1 <= self.stub_base_port <= 65000:
            raise ServiceConfigError("stub_base_port", self.stub_base_port, "must be in 1..65000")
        for key in ("tick_hz", "time_scale", "heartbeat_timeout_s", "ready_timeout_s",
                    "arm_timeout_s", "takeoff_timeout_s", "altitude_m", "climb_speed",
                    "goal_tolerance_m", "settle_timeout_s", "join_speed",
                    "land_descent_speed", "land_handover_m"):
            _positive(key, getattr(self, key))
        if isinstance(self.min_vehicles, bool) or not isinstance(self.min_vehicles, int) \
                or self.min_vehicles < 1:
            raise ServiceConfigError("min_vehicles", self.min_vehicles, "must be an integer >= 1")
        if not isinstance(self.reengage, bool):
            raise ServiceConfigError("reengage", self.reengage, "must be true or false")
        if not 0.05 <= self.deadline_fraction <= 1.0:
            raise ServiceConfigError("deadline_fraction", self.deadline_fraction,
                                     "must be in [0.05, 1.0]")
        if not isinstance(self.stub, int) or not 0 <= self.stub <= 128:
            raise ServiceConfigError("stub", self.stub, "must be an integer in 0..128")
        if self.autopilot not in get_args(AutopilotChoice):
            raise ServiceConfigError("autopilot", self.autopilot,
                                     f"must be one of {get_args(AutopilotChoice)}")
        if self.formation is not None and self.formation not in get_args(FormationChoice):
            raise ServiceConfigError("formation", self.formation,
                                     f"must be one of {get_args(FormationChoice)}")
        if self.controller not in get_args(ControllerChoice):
            raise ServiceConfigError("controller", self.controller,
                                     f"must be one of {get_args(ControllerChoice)}")
        if self.engine not in get_args(EngineChoice):
            raise ServiceConfigError("engine", self.engine,
                                     f"must be one of {get_args(EngineChoice)}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) \
                or not 1 <= self.workers <= 256:
            raise ServiceConfigError("workers", self.workers, "must be an integer in 1..256")
        if self.token is not None and len(self.token) < 8:
            raise ServiceConfigError("token", "***", "must be at least 8 characters")
        if self.safety_separation_m is not None:
            _positive("safety_separation_m", self.safety_separation_m)
        for url in self.links:
            if "://" not in url:
                raise ServiceConfigError("links", url, "must be a URL like udpin://0.0.0.0:14540")
        if self.stub and self.links:
            raise ServiceConfigError("links", self.links, "use either stub vehicles or --connect")
        if self.vehicles is not None:
            ids = self.vehicles
            if (not ids or len(set(ids)) != len(ids)
                    or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 254
                               for v in ids)):
                raise ServiceConfigError("vehicles", list(ids), "must be distinct system ids in "
                                         "1..254, e.g. 1,2,3,4")
        if self.origin is not None and len(self.origin) != 3:
            raise ServiceConfigError("origin", self.origin, "must be [lat, lon, alt_amsl]")

    @property
    def tick_period_s(self) -> float:
        """Simulated seconds per tick: the MPC dt."""
        return 1.0 / self.tick_hz

    @property
    def wall_period_s(self) -> float:
        """Wall-clock seconds per tick: 1 / (tick_hz * time_scale)."""
        return 1.0 / (self.tick_hz * self.time_scale)

    @property
    def deadline_s(self) -> float:
        """Wall-clock solve deadline."""
        return self.deadline_fraction * self.wall_period_s

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    @property
    def auth_required(self) -> bool:
        return not self.loopback


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


_FIELD_NAMES = {f.name for f in fields(ServiceConfig)} - {"extra"}
_TUPLE_KEYS = {"links", "cors_origins"}


def parse_vehicles(value: Any) -> tuple[int, ...]:
    """``"1,2,3,4"`` or ``[1, 2, 3, 4]`` -> (1, 2, 3, 4); errors name the key."""
    items: list[Any]
    if isinstance(value, str):
        items = [v.strip() for v in value.split(",") if v.strip()]
    elif isinstance(value, list | tuple):
        items = list(value)
    else:
        raise ServiceConfigError("vehicles", value, "must be a list of system ids like 1,2,3,4")
    out = []
    for v in items:
        if isinstance(v, str) and v.isdigit():
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ServiceConfigError("vehicles", value, f"{v!r} is not a system id (1..254)")
        out.append(v)
    return tuple(out)


def _coerce(key: str, value: Any) -> Any:
    if key == "vehicles":
        return None if value is None else parse_vehicles(value)
    if key in ("record_dir", "mission") or (key == "signing_key_file" and value is not None):
        if not isinstance(value, str | Path):
            raise ServiceConfigError(key, value, "must be a path string")
        return Path(value)
    if key in _TUPLE_KEYS:
        if isinstance(value, str):
            return (value,)
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
            raise ServiceConfigError(key, value, "must be a list of strings")
        return tuple(value)
    if key == "origin" and value is not None:
        if not isinstance(value, list | tuple) or not all(
                isinstance(v, int | float) for v in value):
            raise ServiceConfigError(key, value, "must be [lat, lon, alt_amsl]")
        return tuple(float(v) for v in value)
    if key in {"port", "stub", "stub_base_port", "min_vehicles", "workers"}:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ServiceConfigError(key, value, "must be an integer")
        return value
    if key in {"host", "token", "scenario", "avoidance", "formation", "autopilot", "controller",
               "engine", "ray_address"}:
        if value is not None and not isinstance(value, str):
            raise ServiceConfigError(key, value, "must be a string")
        return value
    if key in {"record", "reengage", "vehicle_model", "delay_compensation",
               "state_estimation"}:
        if not isinstance(value, bool):
            raise ServiceConfigError(key, value, "must be true or false")
        return value
    if value is None and key in ("safety_separation_m", "signing_key_file"):
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ServiceConfigError(key, value, "must be a number")
    return float(value)


def build_config(values: Mapping[str, Any]) -> ServiceConfig:
    """Typed config from a flat mapping; unknown keys and bad values raise ServiceConfigError."""
    kwargs: dict[str, Any] = {}
    for key, value in values.items():
        if key not in _FIELD_NAMES:
            raise ServiceConfigError(key, value, "unknown key", message=f"unknown config key "
                                     f"{key!r} ({unknown_key_hint(key, _FIELD_NAMES)})")
        kwargs[key] = _coerce(key, value)
    return ServiceConfig(**kwargs)


def read_config_file(path: Path) -> dict[str, Any]:
    """Flat key/value mapping from a TOML file (top level or a ``[service]`` table)."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ServiceConfigError("config", str(path), f"cannot be read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ServiceConfigError("config", str(path), f"is not valid TOML: {exc}",
                                 message=toml_error_message(str(path), exc)) from None
    if "service" in data:
        table = data.pop("service")
        if not isinstance(table, dict):
            raise ServiceConfigError("service", table, "must be a table")
        data = {**data, **table}
    return data


def load_config(path: Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> ServiceConfig:
    """File values (if any) overridden by explicit ones (CLI flags that were given)."""
    values: dict[str, Any] = read_config_file(path) if path is not None else {}
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return build_config(values)
