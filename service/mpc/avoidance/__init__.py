"""Collision-avoidance methods of Section II-D, one module each, chosen by name.

``explicit`` (Eq. 8, NLP via IPOPT), ``penalty-linear`` (Eq. 9, 11-14; l linearised at the warm
start, a QP via OSQP), ``log-barrier`` (Eq. 10, NLP via IPOPT), ``polyhedral`` (Eq. 15-16, QP via
OSQP). All share :class:`AvoidanceMethod`; selection.py decides which obstacles and pairs enter.
Each method registers itself (registry.register) when its module is imported below.
"""

from __future__ import annotations

from ..config import AVOIDANCE_METHODS
from . import explicit, log_barrier, penalty_linear, polyhedral  # noqa: F401 - they register
from .base import AvoidanceMethod
from .registry import get_method

__all__ = ["AVOIDANCE_METHODS", "AvoidanceMethod", "get_method"]
