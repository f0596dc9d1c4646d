"""Collision-avoidance methods of Section II-D, one module each, chosen by name.

``explicit`` (Eq. 8, NLP via IPOPT), ``penalty-linear`` (Eq. 9, 11-14; l linearised at the warm
start, a QP via OSQP), ``log-barrier`` (Eq. 10, NLP via IPOPT), ``polyhedral`` (Eq. 15-16, QP via
OSQP). All share :class:`AvoidanceMethod`; selection.py decides which obstacles and pairs enter.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from ..errors import ConfigError

if TYPE_CHECKING:
    from .base import AvoidanceMethod

AVOIDANCE_METHODS: tuple[str, ...] = ("explicit", "penalty-linear", "log-barrier", "polyhedral")

_MODULES = {
    "explicit": ("explicit", "ExplicitAvoidance"),
    "penalty-linear": ("penalty_linear", "LinearPenaltyAvoidance"),
    "log-barrier": ("log_barrier", "LogBarrierAvoidance"),
    "polyhedral": ("polyhedral", "PolyhedralAvoidance"),
}


def get_method(name: str) -> type[AvoidanceMethod]:
    """The avoidance method class registered under ``name``."""
    if name not in _MODULES:
        raise ConfigError(
            f"unknown avoidance method {name!r}; known methods: {', '.join(AVOIDANCE_METHODS)}"
        )
    module_name, class_name = _MODULES[name]
    module = importlib.import_module(f"{__name__}.{module_name}")
    return getattr(module, class_name)


def __getattr__(name: str):
    if name == "AvoidanceMethod":
        from .base import AvoidanceMethod

        return AvoidanceMethod
    raise AttributeError(name)


__all__ = ["AVOIDANCE_METHODS", "AvoidanceMethod", "get_method"]
