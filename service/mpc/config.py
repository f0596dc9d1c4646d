"""Frozen, validated configuration of the formation MPC (Eq. 5 and Sections II-C, II-D).

Every dataclass checks itself in ``__post_init__`` and raises :class:`ConfigError` naming the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from .errors import ConfigError

#: The avoidance methods of Section II-D by name; each is implemented in service.mpc.avoidance,
#: registered under the same name (the registry refuses any other).
AvoidanceName = Literal["explicit", "penalty-linear", "log-barrier", "polyhedral"]
AVOIDANCE_METHODS: tuple[str, ...] = get_args(AvoidanceName)

_INF = math.inf
#: Default solve budget: this fraction of dt, minus BUDGET_MARGIN_S for what the caller does
#: around the solve (the service's deadline is 0.8 dt, service/control/loop.py).
BUDGET_FRACTION = 0.6
BUDGET_MARGIN_S = 0.01
#: Smallest default budget (s), for very short time steps.
BUDGET_FLOOR_S = 0.005


def _positive(owner: str, name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{owner}.{name} must be a finite number > 0, got {value!r}")


def _non_negative(owner: str, name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise ConfigError(f"{owner}.{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class Limits:
    """Input box, per-axis speed box, jerk bound and position box of Eq. 5 (NED, SI units)."""

    a_max: float = 4.0
    v_max: float = 5.0
    jerk_max: float = 30.0
    p_min: tuple[float, float, float] = (-_INF, -_INF, -_INF)
    p_max: tuple[float, float, float] = (_INF, _INF, _INF)

    def __post_init__(self) -> None:
        _positive("Limits", "a_max", self.a_max)
        _positive("Limits", "v_max", self.v_max)
        _positive("Limits", "jerk_max", self.jerk_max)
        for name in ("p_min", "p_max"):
            box = getattr(self, name)
            if len(box) != 3 or any(not isinstance(b, int | float) or math.isnan(b) for b in box):
                raise ConfigError(f"Limits.{name} must be three numbers (NED), got {box!r}")
            object.__setattr__(self, name, tuple(float(b) for b in box))
        for axis, (lo, hi) in enumerate(zip(self.p_min, self.p_max, strict=True)):
            if lo >= hi:
                raise ConfigError(
                    f"Limits.p_min[{axis}] = {lo} must be below Limits.p_max[{axis}] = {hi}"
                )


@dataclass(frozen=True)
class Weights:
    """Cost weights of Eq. 6/7: Q = diag(q_pos I3, q_vel I3), R = r I3 per vehicle.

    ``terminal`` selects the terminal weight at step K: ``"lqr"`` is the Lyapunov/LQR P of Eq. 18,
    ``"qn"`` is Q_n = qn_scale * Q of Eq. 6.
    """

    q_pos: float = 1.0
    q_vel: float = 0.2
    r: float = 0.1
    terminal: Literal["lqr", "qn"] = "lqr"
    qn_scale: float = 10.0

    def __post_init__(self) -> None:
        _positive("Weights", "q_pos", self.q_pos)
        _positive("Weights", "q_vel", self.q_vel)
        _positive("Weights", "r", self.r)
        _positive("Weights", "qn_scale", self.qn_scale)
        if self.terminal not in ("lqr", "qn"):
            raise ConfigError(f"Weights.terminal must be 'lqr' or 'qn', got {self.terminal!r}")


@dataclass(frozen=True)
class AvoidanceParams:
    """Radii, clearances and weights of the avoidance methods (Eq. 8-16)."""

    r_drone: float = 0.3
    margin: float = 0.2
    l_danger: float = 4.0
    l_allowed: float = 1.0
    penalty_weight: float = 50.0
    barrier_weight: float = 1.0
    sensing_range: float = 15.0
    #: Polyhedral method only: per-axis trust region (m) around the linearisation point, see
    #: avoidance/polyhedral.py. ``inf`` disables it.
    trust_region: float = 0.5
    #: penalty-linear only: keep the polyhedral half-spaces (clearance R_drone + margin) as hard
    #: rows under the penalty. The penalty alone (False, the paper's Eq. 9) lets drones collide
    #: on crossing and forest; see avoidance/penalty_linear.py.
    penalty_backstop: bool = True

    def __post_init__(self) -> None:
        _positive("AvoidanceParams", "r_drone", self.r_drone)
        _non_negative("AvoidanceParams", "margin", self.margin)
        _positive("AvoidanceParams", "l_danger", self.l_danger)
        _positive("AvoidanceParams", "l_allowed", self.l_allowed)
        _positive("AvoidanceParams", "penalty_weight", self.penalty_weight)
        _positive("AvoidanceParams", "barrier_weight", self.barrier_weight)
        _positive("AvoidanceParams", "sensing_range", self.sensing_range)
        if not (isinstance(self.trust_region, int | float) and self.trust_region > 0):
            raise ConfigError(
                f"AvoidanceParams.trust_region must be > 0 (inf: none), got {self.trust_region!r}"
            )
        if not isinstance(self.penalty_backstop, bool):
            raise ConfigError(f"AvoidanceParams.penalty_backstop must be true or false, got "
                              f"{self.penalty_backstop!r}")
        if self.l_allowed > self.l_danger:
            raise ConfigError(
                f"AvoidanceParams.l_allowed ({self.l_allowed}) must not exceed "
                f"AvoidanceParams.l_danger ({self.l_danger})"
            )


@dataclass(frozen=True)
class MPCConfig:
    """The whole MPC: time step, horizons, formation type, avoidance method and sub-configs."""

    dt: float = 0.1
    horizon: int = 20
    control_horizon: int = 10
    formation: Literal["virtual", "consensus"] = "virtual"
    avoidance: str = "polyhedral"
    limits: Limits = field(default_factory=Limits)
    weights: Weights = field(default_factory=Weights)
    avoidance_params: AvoidanceParams = field(default_factory=AvoidanceParams)
    #: IPOPT iteration cap of the NLP methods (explicit, log-barrier); the OSQP methods use
    #: OSQP's own limit.
    max_iter: int = 100
    #: IPOPT's Hessian of the NLP methods: "exact" (second derivatives) or "limited-memory"
    #: (L-BFGS); "method": the method's own (log-barrier limited-memory, explicit exact). The exact
    #: Hessian of the log barrier is indefinite near every obstacle, and IPOPT's inertia
    #: correction then refactors one iteration's KKT system up to 8 times, with no stop in
    #: between (docs/benchmarks.md, "Sixth pass"); L-BFGS is positive definite by construction.
    nlp_hessian: Literal["method", "exact", "limited-memory"] = "method"
    #: Wall-clock budget (s) of one solve; the solvers stop at it and the best plan found so
    #: far is checked and used (see controller.py). A solver construction extends it by its own
    #: duration (FormationMPC.warm_up builds before flight, so none should happen in flight).
    #: None: BUDGET_FRACTION * dt - BUDGET_MARGIN_S (50 ms at 10 Hz); ``inf``: no limit.
    time_budget_s: float | None = None

    @property
    def solve_budget_s(self) -> float:
        """The effective per-solve budget (s)."""
        if self.time_budget_s is not None:
            return float(self.time_budget_s)
        return max(BUDGET_FRACTION * self.dt - BUDGET_MARGIN_S, BUDGET_FLOOR_S)

    def __post_init__(self) -> None:
        _positive("MPCConfig", "dt", self.dt)
        for name in ("horizon", "control_horizon"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"MPCConfig.{name} must be an integer >= 1, got {value!r}")
        if self.control_horizon > self.horizon:
            raise ConfigError(
                f"MPCConfig.control_horizon C = {self.control_horizon} must not exceed "
                f"MPCConfig.horizon K = {self.horizon}"
            )
        if self.formation not in ("virtual", "consensus"):
            raise ConfigError(
                f"MPCConfig.formation must be 'virtual' or 'consensus', got {self.formation!r}"
            )
        if self.avoidance not in AVOIDANCE_METHODS:
            raise ConfigError(
                f"MPCConfig.avoidance {self.avoidance!r} is unknown; known methods: "
                f"{', '.join(AVOIDANCE_METHODS)}"
            )
        mi = self.max_iter
        if isinstance(mi, bool) or not isinstance(mi, int) or mi < 0:
            raise ConfigError(f"MPCConfig.max_iter must be an integer >= 0, got {self.max_iter!r}")
        if self.nlp_hessian not in ("method", "exact", "limited-memory"):
            raise ConfigError("MPCConfig.nlp_hessian must be 'method' (the method's own), "
                              f"'exact' or 'limited-memory', got {self.nlp_hessian!r}")
        tb = self.time_budget_s
        if tb is not None and (isinstance(tb, bool) or not isinstance(tb, int | float)
                               or math.isnan(tb) or tb <= 0):
            raise ConfigError(
                f"MPCConfig.time_budget_s must be a number > 0 (inf: no limit) or None, got {tb!r}"
            )
        for name, cls in (("limits", Limits), ("weights", Weights),
                          ("avoidance_params", AvoidanceParams)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"MPCConfig.{name} must be a {cls.__name__}")
