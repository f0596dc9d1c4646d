"""The avoidance methods by name, filled by the :func:`register` decorator on each method class.

A leaf of the package (as skybrush-server registers its autopilots): it imports no method, and
the methods import it, so no import circle forms. The names a configuration may use are
config.AVOIDANCE_METHODS; a class registered under another name is a programming error.
"""

from __future__ import annotations

from typing import TypeVar

from ..config import AVOIDANCE_METHODS
from ..errors import ConfigError
from .base import AvoidanceMethod

M = TypeVar("M", bound=type[AvoidanceMethod])

_METHODS: dict[str, type[AvoidanceMethod]] = {}


def register(cls: M) -> M:
    """Class decorator: make ``cls`` the method of its ``name``."""
    if cls.name not in AVOIDANCE_METHODS:
        raise TypeError(f"{cls.__name__}.name {cls.name!r} is not one of config.AVOIDANCE_METHODS "
                        f"({', '.join(AVOIDANCE_METHODS)})")
    if _METHODS.get(cls.name, cls) is not cls:
        raise TypeError(f"two avoidance methods named {cls.name!r}: "
                        f"{_METHODS[cls.name].__name__} and {cls.__name__}")
    _METHODS[cls.name] = cls
    return cls


def get_method(name: str) -> type[AvoidanceMethod]:
    """The avoidance method class registered under ``name``."""
    try:
        return _METHODS[name]
    except KeyError:
        raise ConfigError(
            f"unknown avoidance method {name!r}; known methods: {', '.join(AVOIDANCE_METHODS)}"
        ) from None


def registered() -> tuple[str, ...]:
    """Names of the registered methods, in registration order."""
    return tuple(_METHODS)
