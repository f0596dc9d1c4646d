"""Stage 4 of the tick: the solve request, from settings built once per change.

The controller settings a tick flies (the operator's, at the tick's ``dt``, with the phase's
speed limit) and the formation of a vehicle set are rebuilt only when what they are made of
changes (``SetupCache``), not every tick.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.control.demand import FlightPlan
from service.control.solver import Obstacle, SolveKey, SolveRequest
from service.heading import LEVEL, HeadingProfile, LevelHeading, heading_profile
from service.mpc import FormationSpec, MPCConfig, MPCResult
from service.reference import Reference, reference_window

SPEED_MARGIN = 0.002    # solver states are clipped to (1 - this) * v_max per axis


def solve_key(cfg: MPCConfig, sysids: tuple[int, ...], offsets: np.ndarray) -> SolveKey:
    """What the solver is built for: a tick whose key differs needs another solver."""
    return (cfg, sysids, np.asarray(offsets, float).tobytes())


def clip_speed(x0: np.ndarray, v_max: float) -> np.ndarray:
    """States for the solver with each velocity component inside the speed box.

    A real vehicle lags the commanded acceleration (the stubs by 0.15 s), so one the plan
    drives at ``v_max`` overshoots it a little. Planned from a velocity outside the box, the
    speed constraint of Eq. 5 cannot hold at step 1 (the jerk bound keeps the first input near
    the last one), the QP is infeasible, and every tick falls back to braking at full speed.
    The measured state is kept for the fallbacks and the metrics.
    """
    out = np.array(x0, dtype=float, copy=True)
    bound = v_max * (1.0 - SPEED_MARGIN)
    out[:, 3:] = np.clip(out[:, 3:], -bound, bound)
    return out


@dataclass(frozen=True)
class Setup:
    """What a solve for one vehicle set is built for."""

    config: MPCConfig
    sysids: tuple[int, ...]
    formation: FormationSpec
    key: SolveKey
    # The plan's turn-limited heading (service.heading), or LEVEL for a plan flown level.
    heading: HeadingProfile | LevelHeading | None = None


#: Heading profiles kept (one per reference and a_max: the phases of a mission and a change).
KEEP_HEADINGS = 4


class SetupCache:
    """The last tick's settings and formation, rebuilt when their inputs change."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self._config: tuple[MPCConfig, float | None, MPCConfig] | None = None
        self._setup: tuple[MPCConfig, FlightPlan, Setup] | None = None
        # By (reference, a_max): a profile is a pure function of both, and extending one from
        # the start again after a settings change (the rejoin's speed limit) is work wasted.
        self._headings: list[tuple[Reference, float, HeadingProfile | None]] = []

    def config(self, base: MPCConfig, v_max: float | None) -> MPCConfig:
        """``base`` at the tick's dt with the phase's speed limit ``v_max`` (if tighter)."""
        cached = self._config
        if cached is not None and cached[1] == v_max and cached[0] == base:
            return cached[2]
        cfg = replace(base, dt=self.dt)
        if v_max is not None and v_max < cfg.limits.v_max:
            cfg = replace(cfg, limits=replace(cfg.limits, v_max=v_max))
        self._config = (base, v_max, cfg)
        return cfg

    def setup(self, cfg: MPCConfig, plan: FlightPlan, sysids: tuple[int, ...]) -> Setup:
        cached = self._setup
        if (cached is not None and cached[0] is cfg and cached[1] is plan
                and cached[2].sysids == sysids):
            return cached[2]
        offsets = plan.offsets_for(sysids)
        setup = Setup(cfg, sysids, FormationSpec(offsets=offsets), solve_key(cfg, sysids, offsets),
                      self.heading(plan, cfg.limits.a_max))
        self._setup = (cfg, plan, setup)
        return setup

    def heading(self, plan: FlightPlan, a_max: float) -> HeadingProfile | LevelHeading | None:
        """The turn-limited heading of ``plan`` for vehicles of ``a_max`` (all of its offsets
        count: the limit does not change as vehicles leave and come back); LEVEL for a plan
        flown level (the take-off)."""
        if plan.level:
            return LEVEL
        # Only the newest profile of this reference is what is being flown: another a_max
        # continues it (an older one of the same a_max would jump back to its own heading).
        latest = [(acc, profile) for ref, acc, profile in self._headings if ref is plan.reference]
        if latest and latest[-1][0] == a_max:
            return latest[-1][1]
        previous = latest[-1][1] if latest else None
        profile = heading_profile(plan.reference, plan.offsets, a_max, previous)
        self._headings = [*self._headings[-(KEEP_HEADINGS - 1):], (plan.reference, a_max, profile)]
        return profile


def solve_request(setup: Setup, plan: FlightPlan, t_ref: float, x0: np.ndarray,
                  u_prev: np.ndarray, obstacles: tuple[Obstacle, ...],
                  warm: MPCResult | None, pair_grow: np.ndarray | None = None,
                  ) -> tuple[SolveRequest, np.ndarray, np.ndarray]:
    """The request for a solve from ``x0`` toward ``plan``'s reference from ``t_ref`` on, and
    that reference window (positions, velocities); the formation turns with the setup's
    heading profile, the pair separations grow by ``pair_grow`` (N,)."""
    cfg = setup.config
    ref_pos, ref_vel = reference_window(plan.reference, t_ref, cfg.dt, cfg.horizon)
    rotations = (None if setup.heading is None else
                 setup.heading.rotations(t_ref + cfg.dt * np.arange(cfg.horizon + 1)))
    request = SolveRequest(setup.key, cfg, setup.formation, clip_speed(x0, cfg.limits.v_max),
                           u_prev, ref_pos, ref_vel, obstacles, warm, rotations, pair_grow)
    return request, ref_pos, ref_vel
