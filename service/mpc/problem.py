"""What every avoidance method receives: the fixed problem structure and the per-tick data."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .config import MPCConfig
from .cost import TrackingCost
from .layout import Layout
from .model import rollout
from .obstacles import Obstacle


@dataclass(frozen=True, eq=False)
class Problem:
    """Fixed per controller: config, model, variable layout and tracking cost."""

    config: MPCConfig
    layout: Layout
    cost: TrackingCost
    a: np.ndarray
    b: np.ndarray

    @property
    def n(self) -> int:
        return self.layout.n

    def plan_states(self, x0: np.ndarray, u_blocks: np.ndarray) -> np.ndarray:
        """States (K + 1, N, 6) from ``x0`` of input blocks (C, N, 3), block min(s, C - 1)
        applied at step s."""
        return rollout(self.a, self.b, x0, u_blocks[self.layout.hold])


@dataclass(frozen=True, eq=False)
class Tick:
    """One solve's data. ``obstacles`` are the sensed ones at t = 0; ``obstacle_pairs`` the
    (drone, obstacle index) combinations and ``pairs`` the drone pairs (i < j) that can come
    within reach during the horizon. ``guess_u`` (C, N, 3) / ``guess_x`` (K + 1, N, 6) is the
    warm start (shifted previous plan, re-propagated from x0), also the linearisation point.
    ``deadline`` is the time.perf_counter() value by which the method must have returned.
    """

    x0: np.ndarray
    u_prev: np.ndarray
    xd: np.ndarray
    drel: np.ndarray
    obstacles: tuple[Obstacle, ...]
    obstacle_pairs: tuple[tuple[int, int], ...]
    pairs: tuple[tuple[int, int], ...]
    guess_u: np.ndarray
    guess_x: np.ndarray
    warm_from_solution: bool
    q: np.ndarray = field(default_factory=lambda: np.zeros(0))
    deadline: float = math.inf
    # (N,) position uncertainty per drone (m): each pair keeps 2 R_drone + margin + the sum
    # (capped; service.mpc.separation). Empty: no growth.
    pair_grow: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # (3,) where the solve's frame is in the caller's (fleet) frame: every position of the tick
    # (x0, xd, guess_x, obstacles) is relative to it; absolute bounds (Limits.p_min / p_max)
    # are shifted by it (FormationMPC._tick).
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class MethodOutput:
    """A method's raw answer; the controller turns it into an MPCResult (or a fallback).

    ``truncated``: the solver stopped at its time or iteration limit before converging, and
    ``u_blocks`` is its last iterate; the controller accepts it only after checking it.
    """

    u_blocks: np.ndarray
    ok: bool
    status: str
    iterations: int
    build_time_s: float = 0.0
    n_obstacle_terms: int = 0
    n_pair_terms: int = 0
    slack: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)
    truncated: bool = False
