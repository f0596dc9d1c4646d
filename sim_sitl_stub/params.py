"""The PARAM protocol's parameter table of one vehicle (names, types, values, wire encoding).

PX4 puts integer parameters into PARAM_VALUE.param_value *bytewise* (the int32's bits read as a
float, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot *casts* them to float
(PARAM_ENCODE_C_CAST). Each personality picks its encoding; clients such as MAVSDK decode by the
autopilot type of the heartbeat.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

from .errors import StubError

MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
INT_TYPES = frozenset({1, 2, 3, 4, 5, 6})

Encoding = Literal["bytewise", "c_cast"]


class ParamError(StubError, KeyError):
    """An unknown parameter name or index, or a value it cannot take."""


@dataclass
class Param:
    name: str
    value: float
    param_type: int
    minimum: float = -math.inf
    maximum: float = math.inf


class ParamTable:
    """Ordered parameters (index = definition order), with PARAM_VALUE wire encoding."""

    def __init__(self, params: list[Param], encoding: Encoding) -> None:
        for p in params:
            if len(p.name) > 16:
                raise ParamError(f"parameter name {p.name!r} is longer than 16 characters")
        self._params = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.encoding = encoding

    def __len__(self) -> int:
        return len(self._order)

    def __iter__(self) -> Iterator[Param]:
        return (self._params[n] for n in self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._params

    def get(self, name: str) -> float:
        try:
            return self._params[name].value
        except KeyError:
            raise ParamError(f"no parameter named {name!r}") from None

    def index_of(self, name: str) -> int:
        return self._order.index(name)

    def by_index(self, index: int) -> Param:
        if not 0 <= index < len(self._order):
            raise ParamError(f"parameter index {index} out of range 0..{len(self._order) - 1}")
        return self._params[self._order[index]]

    def by_name(self, name: str) -> Param:
        try:
            return self._params[name]
        except KeyError:
            raise ParamError(f"no parameter named {name!r}") from None

    def set(self, name: str, value: float) -> Param:
        """Set a parameter from its *decoded* value; ints are rounded, bounds enforced."""
        p = self.by_name(name)
        if not math.isfinite(value):
            raise ParamError(f"parameter {name}: value {value!r} is not finite")
        if p.param_type in INT_TYPES:
            value = float(round(value))
        if not p.minimum <= value <= p.maximum:
            raise ParamError(f"parameter {name}: {value} outside [{p.minimum}, {p.maximum}]")
        p.value = value
        return p

    def set_from_wire(self, name: str, wire_value: float, wire_type: int) -> Param:
        """PARAM_SET: decode the float field according to this table's encoding and set."""
        p = self.by_name(name)
        is_int = p.param_type in INT_TYPES or wire_type in INT_TYPES
        if is_int and self.encoding == "bytewise":
            value = float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
        else:
            value = float(wire_value)
        return self.set(name, value)

    def wire_value(self, p: Param) -> float:
        """The float to put into PARAM_VALUE.param_value for ``p``."""
        if p.param_type in INT_TYPES and self.encoding == "bytewise":
            return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
        return float(p.value)
