"""Service configuration: parsed once at the edge (CLI flags + optional TOML) into frozen objects.

Every error names the offending key and value (and the file it came from), so an operator can
fix a config file without reading the code. Keys in a TOML file are the field names of
:class:`ServiceConfig` (top level, or under a ``[service]`` table); CLI flags override file
values. The fields are typed and bounded by pydantic (service/schema.py): :class:`ServiceConfig`
is a pydantic dataclass, so it validates when built (``ServiceConfig(port=70000)`` raises
:class:`ServiceConfigError`) and stays a frozen dataclass (``dataclasses.replace`` validates
again).
"""

from __future__ import annotations

import functools
import ipaddress
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, ConfigDict, Field, ValidationError, field_validator
from pydantic import model_validator as _model_validator
from pydantic.dataclasses import dataclass

from service import bounds as B
from service.schema import (
    TYPO_CUTOFF,
    Flag,
    Positive,
    Text,
    describe,
    toml_error_message,
    unknown_key_hint,
)

__all__ = [
    "TYPO_CUTOFF",
    "ServiceConfig",
    "ServiceConfigError",
    "build_config",
    "is_loopback",
    "load_config",
    "parse_vehicles",
    "read_config_file",
    "toml_error_message",
    "unknown_key_hint",
]

AutopilotChoice = Literal["px4", "ardupilot", "mixed"]
FormationChoice = Literal["virtual", "consensus"]
ControllerChoice = Literal["centralized", "distributed"]
_SECRET = "***"   # a bad token is named, never shown
EngineChoice = Literal["local", "process", "ray"]


class ServiceConfigError(ValueError):
    """A configuration key has an invalid value (the message names both, and the file)."""

    def __init__(self, key: str, value: object, why: str, *, message: str | None = None,
                 source: str | None = None) -> None:
        shown = _SECRET if key == "token" and value is not None else value
        if message is None:
            message = (f"{source}: {key} = {shown!r}: {why}" if source
                       else f"config key {key!r} = {shown!r}: {why}")
        elif source and not message.startswith(f"{source}:"):
            message = f"{source}: {message}"
        super().__init__(message)
        self.key = key
        self.value = shown          # never the secret itself
        self.why = why
        self.source = source

    def in_file(self, source: str) -> ServiceConfigError:
        """The same error, told as coming from ``source`` (the config file)."""
        if self.source is not None:
            return self
        plain = f"config key {self.key!r} = "
        text = str(self)
        message = None if text.startswith(plain) else text
        return ServiceConfigError(self.key, self.value, self.why, message=message, source=source)


def _one_or_many(value: Any) -> Any:
    return (value,) if isinstance(value, str) else value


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


def _vehicles(value: Any) -> Any:
    return None if value is None else parse_vehicles(value)


def _origin(value: Any) -> Any:
    if value is not None and (not isinstance(value, list | tuple) or len(value) != 3):
        raise ServiceConfigError("origin", value, "must be [lat, lon, alt_amsl]")
    return value


Port = Annotated[int, Field(strict=True, ge=0, le=65535)]
SystemId = Annotated[int, Field(strict=True, ge=1, le=B.VEHICLES_MAX)]
Strings = Annotated[tuple[Text, ...], BeforeValidator(_one_or_many)]
Vehicles = Annotated[tuple[SystemId, ...] | None, BeforeValidator(_vehicles)]
Degrees = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Origin = Annotated[tuple[Degrees, Degrees, Degrees] | None, BeforeValidator(_origin)]


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class ServiceConfig:
    """Everything ``formation-gcs serve`` needs, validated when built."""

    host: Text = "127.0.0.1"
    port: Port = 8000
    tick_hz: Positive = 10.0
    time_scale: Positive = 1.0       # simulated s per wall s (stubs and loop sped up alike)
    deadline_fraction: Annotated[float, Field(strict=True, ge=0.05, le=1.0)] = 0.8
                                     # solve deadline as a fraction of the tick period
    token: Annotated[str, Field(strict=True, min_length=8)] | None = None
    cors_origins: Strings = ()
    record_dir: Path = Path("recordings")
    record: Flag = True
    scenario: Text | None = None     # name or TOML path: mission, formation, obstacles, MPC
    mission: Path | None = None      # QGroundControl .plan: its waypoints replace the mission
    avoidance: Text | None = None    # overrides the scenario's avoidance method
    formation: FormationChoice | None = None
    controller: ControllerChoice = "centralized"   # one fleet MPC, or one QP per vehicle
    engine: EngineChoice = "local"   # distributed: where the vehicle QPs run (service/engines.py)
    workers: Annotated[int, Field(strict=True, ge=1, le=256)] = 2
                                     # distributed process / ray engine: workers
    ray_address: Text | None = None  # ray engine: cluster to join; None: a local Ray instance
    links: Strings = ()              # mavlink_bridge link URLs (--connect)
    stub: Annotated[int, Field(strict=True, ge=0, le=128)] = 0
                                     # start this many stub vehicles (0 = none)
    autopilot: AutopilotChoice = "px4"
    stub_base_port: Annotated[int, Field(strict=True, ge=1, le=65000)] = 14540
                                     # PX4 SITL layout: vehicle i on UDP base + i
    origin: Origin = None            # [lat, lon, alt_amsl] of the fleet frame
    heartbeat_timeout_s: Positive = 3.0
    ready_timeout_s: Positive = 60.0  # waiting for vehicles to report a valid position (sim. s)
    arm_timeout_s: Positive = 30.0   # arming retried while refused, within this (simulated s)
    takeoff_timeout_s: Positive = 60.0
    altitude_m: Positive = 5.0       # default formation altitude when a mission does not say
    climb_speed: Positive = 1.5      # m/s, PX4 climb flown by the controller
    goal_tolerance_m: Positive = 1.0
    settle_timeout_s: Positive = 15.0  # after the reference ends, wait this long for the fleet
    safety_separation_m: Positive | None = None   # None: 2 * r_drone
    # Mission policies (docs/service.md, "Mission lifecycle"):
    reengage: Flag = True            # re-engage a vehicle back in reach while flying
    min_vehicles: Annotated[int, Field(strict=True, ge=1)] = 2
                                     # fewest vehicles a mission flies with (capped at the fleet)
    join_speed: Positive = 1.0       # m/s speed limit while joining / spreading to land
    land_descent_speed: Positive = 0.5  # m/s descent of the fleet under the controller
    land_handover_m: Positive = 1.0  # height above ground where the autopilots take the landing
    vehicle_model: Flag = True       # invert each vehicle's identified gain and drag
                                     # (service/control/identification.py); False: as planned
    delay_compensation: Flag = True  # predict each fix over its link delay before solving
    state_estimation: Flag = True    # velocity from the fixes' motion, not as reported
                                     # (service/control/estimation.py)
    vehicles: Vehicles = None        # the pinned fleet (system ids); None: all admitted
    signing_key_file: Path | None = None       # MAVLink 2 signing key (mavlink_bridge.signing)

    @field_validator("links")
    @classmethod
    def _urls(cls, links: tuple[str, ...]) -> tuple[str, ...]:
        for url in links:
            if "://" not in url:
                raise ServiceConfigError("links", url, "must be a URL like udpin://0.0.0.0:14540")
        return links

    @field_validator("vehicles")
    @classmethod
    def _distinct(cls, ids: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if ids is not None and (not ids or len(set(ids)) != len(ids)):
            raise ServiceConfigError("vehicles", list(ids), "must be distinct system ids in "
                                     "1..254, e.g. 1,2,3,4")
        return ids

    @_model_validator(mode="after")
    def _exclusive(self) -> ServiceConfig:
        if self.stub and self.links:
            raise ServiceConfigError("links", self.links, "use either stub vehicles or --connect")
        return self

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




def _config_error(exc: ValidationError, data: Any = None) -> ServiceConfigError:
    """The first error as a ServiceConfigError; one raised by a validator passes as it is."""
    first = exc.errors(include_url=False)[0]
    raised = (first.get("ctx") or {}).get("error")
    if isinstance(raised, ServiceConfigError):
        return raised
    d = describe(exc, data)
    if first["type"] == "unexpected_keyword_argument":
        return _unknown_key(d.key, d.value)
    key = d.key.split("[", 1)[0].split(".", 1)[0]   # a flat table: the field ("vehicles[0]")
    value = data.get(key, d.value) if isinstance(data, Mapping) else d.value
    return ServiceConfigError(key, value, d.why)


def _validating(init: Callable[..., None]) -> Callable[..., None]:
    @functools.wraps(init)
    def __init__(self: ServiceConfig, *args: Any, **kwargs: Any) -> None:
        try:
            init(self, *args, **kwargs)
        except ValidationError as exc:
            raise _config_error(exc, kwargs) from None

    return __init__


# pydantic generates __init__ (a class body's own would be replaced): wrapped after the fact so
# that building one raises the error type every caller knows.
ServiceConfig.__init__ = _validating(ServiceConfig.__init__)  # type: ignore[method-assign]

_FIELD_NAMES = frozenset(ServiceConfig.__dataclass_fields__)


def _unknown_key(key: str, value: Any) -> ServiceConfigError:
    return ServiceConfigError(key, value, "unknown key", message=f"unknown config key "
                              f"{key!r} ({unknown_key_hint(key, _FIELD_NAMES)})")


def build_config(values: Mapping[str, Any], *, source: str | None = None,
                 from_file: frozenset[str] = frozenset()) -> ServiceConfig:
    """Typed config from a flat mapping; unknown keys and bad values raise ServiceConfigError.

    An error about a key in ``from_file`` names ``source`` (the file) too."""
    try:
        for key, value in values.items():
            if key not in _FIELD_NAMES:
                raise _unknown_key(key, value)
        return ServiceConfig(**values)
    except ServiceConfigError as exc:
        if source is not None and exc.key in from_file:
            raise exc.in_file(source) from None
        raise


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
            raise ServiceConfigError("service", table, "must be a table", source=str(path))
        data = {**data, **table}
    return data


def load_config(path: Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> ServiceConfig:
    """File values (if any) overridden by explicit ones (CLI flags that were given)."""
    values: dict[str, Any] = read_config_file(path) if path is not None else {}
    flags = {k: v for k, v in (overrides or {}).items() if v is not None}
    from_file = frozenset(values) - frozenset(flags)
    values.update(flags)
    return build_config(values, source=None if path is None else str(path), from_file=from_file)
