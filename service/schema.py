"""What config files, scenario files and the REST API share: pydantic field types and errors.

One mechanism for every input an operator writes: a pydantic model per table (or request
body), fields typed with the annotated types below (their bounds come from service/bounds.py, so
a scenario file and a ``PATCH /api/controller`` refuse the same values), validated once where
the input enters and turned into frozen objects the rest of the code receives.

Scalars are strict: TOML's ``"80"`` is not a port and ``"yes"`` is not true (pydantic's lax mode
would take both); an integer is accepted where a number is expected. Containers are lax, so a
TOML array fills a tuple. A :class:`pydantic.ValidationError` becomes one line naming the key
(as a dotted path, ``mpc.limits.a_max`` or ``obstacles[2].radius``) and the value, see
:func:`describe`.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict, ValidationError
from pydantic import model_validator as _model_validator
from pydantic_core import PydanticCustomError

from service import bounds as B

__all__ = [
    "TYPO_CUTOFF",
    "Described",
    "Flag",
    "Integer",
    "Number",
    "Table",
    "Text",
    "describe",
    "dotted",
    "toml_error_message",
    "unknown_key_hint",
]

# ---------------------------------------------------------------------------------- scalars

def _not_nan(value: float) -> float:
    if math.isnan(value):
        raise PydanticCustomError("nan", "must be a number (not NaN)")
    return value


#: A finite number (an integer is taken as one).
Number = Annotated[float, Strict(), Field(allow_inf_nan=False)]
#: A number that may be +-inf (an open bound), never NaN.
Bound = Annotated[float, Strict(), AfterValidator(_not_nan)]
Integer = Annotated[int, Strict()]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]
Positive = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]

# ---------------------------------------------------------- geometry (API and scenario files)
#: Fleet NED, m: north/east within 100 km of the origin, down within +-10 km.
North = Annotated[float, Strict(), Field(ge=-B.HORIZONTAL_M, le=B.HORIZONTAL_M,
                                         allow_inf_nan=False)]
Down = Annotated[float, Strict(), Field(ge=B.DOWN_MIN_M, le=B.DOWN_MAX_M, allow_inf_nan=False)]
OffsetCoord = Annotated[float, Strict(), Field(ge=-B.OFFSET_MAX_M, le=B.OFFSET_MAX_M,
                                               allow_inf_nan=False)]
ObstacleSpeed = Annotated[float, Strict(), Field(ge=-B.OBSTACLE_SPEED_MAX_MPS,
                                                 le=B.OBSTACLE_SPEED_MAX_MPS,
                                                 allow_inf_nan=False)]
ObstacleRadius = Annotated[float, Strict(), Field(gt=0, le=B.OBSTACLE_RADIUS_MAX_M,
                                                  allow_inf_nan=False)]

# ------------------------------------------------------- controller fields (API and scenario)
# The MPC's own lower bounds (service/mpc/config.py) and the physical upper bounds of
# service/bounds.py. The REST API's update models use the same types.
AccelMax = Annotated[float, Strict(), Field(gt=0, le=B.ACCEL_MAX_MPS2, allow_inf_nan=False)]
VelMax = Annotated[float, Strict(), Field(gt=0, le=B.VEL_MAX_MPS, allow_inf_nan=False)]
JerkMax = Annotated[float, Strict(), Field(gt=0, le=B.JERK_MAX_MPS3, allow_inf_nan=False)]
Weight = Annotated[float, Strict(), Field(gt=0, le=B.WEIGHT_MAX, allow_inf_nan=False)]
PenaltyWeight = Annotated[float, Strict(), Field(gt=0, le=B.PENALTY_WEIGHT_MAX,
                                                 allow_inf_nan=False)]
DroneRadius = Annotated[float, Strict(), Field(gt=0, le=B.DRONE_RADIUS_MAX_M,
                                               allow_inf_nan=False)]
Distance = Annotated[float, Strict(), Field(gt=0, le=B.DISTANCE_MAX_M, allow_inf_nan=False)]
Clearance = Annotated[float, Strict(), Field(ge=0, le=B.DISTANCE_MAX_M, allow_inf_nan=False)]
SensingRange = Annotated[float, Strict(), Field(gt=0, le=B.SENSING_RANGE_MAX_M,
                                                allow_inf_nan=False)]
#: The polyhedral trust region: a distance, or inf for none.
TrustRegion = Annotated[float, Strict(), Field(gt=0), AfterValidator(_not_nan)]
Horizon = Annotated[int, Strict(), Field(ge=1, le=B.HORIZON_MAX)]
MaxIter = Annotated[int, Strict(), Field(ge=0, le=B.MAX_ITER_MAX)]

# ------------------------------------------------------------------------------------ tables

TYPO_CUTOFF = 0.6


def unknown_key_hint(key: str, known: Iterable[str]) -> str:
    """``did you mean 'x'?`` for the closest known key (difflib), else the list of known ones."""
    names = sorted(known)
    close = difflib.get_close_matches(key, names, n=1, cutoff=TYPO_CUTOFF)
    return f"did you mean {close[0]!r}?" if close else f"known: {', '.join(names)}"


class Table(BaseModel):
    """A table of a TOML file: frozen, every key known. An unknown key is reported with the
    closest known one before anything else of the table, since a misspelt key usually also
    leaves a required one missing."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    @_model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            known = set(cls.model_fields)
            for key, value in data.items():
                if key not in known:
                    raise PydanticCustomError(
                        "unknown_key", "unknown key {key!r} ({hint})",
                        {"key": key, "value": value, "hint": unknown_key_hint(key, known)})
        return data

    def given(self) -> dict[str, Any]:
        """The keys the file set (not the defaults), nested tables as dicts."""
        return self.model_dump(exclude_unset=True)


# ------------------------------------------------------------------------------------ errors

@dataclass(frozen=True)
class Described:
    """One validation error as an operator reads it: ``key = value: why``."""

    key: str          # dotted path; "" for the whole document
    value: Any
    why: str
    unknown: bool = False   # an unknown key (``why`` then holds the hint)
    table: str = ""         # the table holding an unknown key ("" = top level)


_WHY = {
    "int_type": "must be an integer", "int_from_float": "must be an integer",
    "int_parsing": "must be an integer", "float_type": "must be a number",
    "float_parsing": "must be a number", "finite_number": "must be a finite number",
    "bool_type": "must be true or false", "bool_parsing": "must be true or false",
    "string_type": "must be a string", "missing": "missing required key",
    "model_type": "must be a table", "dict_type": "must be a table",
    "model_attributes_type": "must be a table",
    "list_type": "must be a list", "tuple_type": "must be a list",
    "path_type": "must be a path string",
}
_TAGS = ("kind", "shape")   # the discriminator keys of the scenario tables
_BOUND = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
          "less_than_equal": "<="}


def dotted(loc: Sequence[str | int], data: Any = None) -> str:
    """``("obstacles", 0, "radius")`` -> ``obstacles[0].radius``. With the input ``data``, the
    tags pydantic puts in the path of a discriminated union (``reference.waypoints.speed`` for
    ``kind = "waypoints"``) are left out: a tag is a value of the table's discriminator."""
    out = ""
    node = data
    fresh = True      # just entered ``node``: its union tag may come next in the path
    for part in loc:
        if fresh and isinstance(node, Mapping) and isinstance(part, str) and any(
                node.get(tag) == part for tag in _TAGS):
            fresh = False
            continue   # the union's tag, not a key of the table
        if isinstance(part, int):
            out += f"[{part}]"
            node = node[part] if isinstance(node, list) and 0 <= part < len(node) else None
        else:
            out += f".{part}" if out else str(part)
            node = node.get(part) if isinstance(node, Mapping) else None
        fresh = True
    return out


def _why(err: Mapping[str, Any]) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    if kind in _BOUND:
        limit = next(iter(ctx.values()))
        shown = f"{limit:g}" if isinstance(limit, float) else str(limit)
        return f"must be {_BOUND[kind]} {shown}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected', '')}"
    if kind in _WHY:
        return _WHY[kind]
    if kind == "string_too_short":
        return f"must be at least {ctx.get('min_length')} characters"
    if kind == "too_short":
        return f"must have at least {ctx.get('min_length')} items"
    if kind == "too_long":
        return f"must have at most {ctx.get('max_length')} items"
    if kind == "union_tag_invalid":
        return f"must be one of {ctx.get('expected_tags', '')}"
    msg = str(err.get("msg", "invalid"))
    return re.sub(r"^(Value|Assertion) error, ", "", msg)


def describe(exc: ValidationError, data: Any = None) -> Described:
    """The first error of ``exc`` (the one an operator fixes first), with the dotted key."""
    err = exc.errors(include_url=False)[0]
    loc = tuple(err["loc"])
    ctx = err.get("ctx") or {}
    if err["type"] == "unknown_key":
        table = dotted(loc, data)
        key = f"{table}.{ctx['key']}" if table else str(ctx["key"])
        return Described(key, ctx["value"], str(ctx["hint"]), unknown=True, table=table)
    if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
        key = dotted((*loc, ctx.get("discriminator", "kind").strip("'")), data)
        if err["type"] == "union_tag_not_found":
            return Described(key, None, "missing required key")
        return Described(key, ctx.get("tag"), _why(err))
    value = err.get("input")
    if err["type"] == "missing":
        value = None
    return Described(dotted(loc, data), value, _why(err))


_TOML_POSITION = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def toml_error_message(source: str, err: tomllib.TOMLDecodeError) -> str:
    """``FILE, line L, column C: invalid TOML: why`` from tomllib's message."""
    text = str(err)
    m = _TOML_POSITION.search(text)
    if m is None:
        return f"{source}: invalid TOML: {text}"
    why = _TOML_POSITION.sub("", text)
    return f"{source}, line {m.group(1)}, column {m.group(2)}: invalid TOML: {why}"
