"""The one fallback policy: what a tick flies after its solve -- a fresh plan, the last good
plan shifted, or braking. Used by the live loop (service.control.loop) and by the offline
closed loop (``formation-gcs simulate``, service.simulation.closed_loop) alike.

It lives here, beside the loop, and not in service.mpc: the core hands back a result with
``success`` and leaves the fallback to its caller (a failed result still carries a finite plan,
its previous one shifted or braking, as the next solve's warm start; it is never flown as
such), and the policy needs what only a caller knows -- whether the solve was late, and the
obstacles known *now* rather than when the plan was made.

The policy (docs/control.md, "Fallback policy"), a pure function of the solve's outcome and
the previous plan:

* a fresh, flyable, finite solve -> its first input (age 0);
* a late or failed solve -> the last good plan shifted by one more step (``shifted_plan``) while
  (a) it has been shifted at most ``max_age`` times (the control horizon C: the inputs flown are
  then all optimised ones; beyond C a move-blocked plan only repeats its last input, which nobody
  optimised for the obstacles now in view), (b) it still has a step of its own left (K - 1), and
  (c) its predicted positions keep ``clear_m`` from every obstacle known now (one lost or
  appeared since it was made);
* otherwise braking (``braking_input``: per-axis deceleration toward rest within the
  acceleration box, no overshoot past zero speed) until a solve succeeds again. At rest braking
  sends zero, and since each tick brakes the velocity it measures, it damps any drift: the
  vehicles stop and stay stopped where they are. (A tick that cannot run at all flies the
  autopilot's position hold instead: ControlLoop.hold_controlled and the watchdog.)

Success and finiteness are checked here and only here; every input leaves finite and clipped
to the acceleration box.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from service.mpc import (
    Cylinder,
    Limits,
    MPCConfig,
    MPCResult,
    Prism,
    at_time,
    braking_input,
    clearance,
    shifted_plan,
)

Source = Literal["solve", "shifted", "brake"]

NON_FINITE = "solver returned a non-finite plan"
LATE = "solve missed its deadline"


@dataclass(frozen=True)
class Decision:
    inputs: np.ndarray            # (N, 3), finite, within the acceleration box
    plan: MPCResult | None        # the plan the inputs came from (kept for the next tick)
    source: Source
    reason: str                   # why a fallback was used ("" for a clean fresh solve)
    age: int = 0                  # steps the plan has been shifted since it was solved
    # The solve came back and is not a clean success (raised, failed, non-finite, or a
    # distributed plan with braking vehicles); a late solve is not a failure.
    failed: bool = False
    why: str = ""                 # what was wrong with the solve ("" when nothing was)

    @property
    def failure(self) -> str:
        """The solve's failure in words, as events report it."""
        return failure_text(self.why)


def failure_text(why: str) -> str:
    return f"solve failed: {why}"


def _finite_plan(result: MPCResult | None, n: int) -> bool:
    if result is None:
        return False
    u = np.asarray(result.u)
    x = np.asarray(result.x)
    return (u.ndim == 3 and u.shape[1] == n and u.shape[0] >= 1
            and bool(np.all(np.isfinite(u))) and bool(np.all(np.isfinite(x))))


def _clip(u: np.ndarray, limits: Limits) -> np.ndarray:
    return np.asarray(np.clip(u, -limits.a_max, limits.a_max))


def plan_clear(plan: MPCResult, obstacles: Sequence[Cylinder | Prism], clear_m: float,
               dt: float) -> bool:
    """True when every predicted position of ``plan`` (steps 1..K) keeps ``clear_m`` from
    each obstacle as it is predicted then (moving ones advanced by their velocity)."""
    x = np.asarray(plan.x)
    for obs in obstacles:
        for step in range(1, x.shape[0]):
            pos = x[step, :, :3]
            moved = at_time(obs, step * dt)
            inside_z = (pos[:, 2] >= moved.z_min) & (pos[:, 2] <= moved.z_max)
            if inside_z.any() and float(np.min(np.asarray(
                    clearance(moved, pos[inside_z]), float))) < clear_m:
                return False
    return True


def _shift(previous: MPCResult | None, n: int, age: int, max_age: int) -> MPCResult | None:
    # shifted_plan repeats the last input forever; a plan is only trusted for max_age steps.
    if previous is None or not _finite_plan(previous, n):
        return None
    if age + 1 > min(max_age, previous.u.shape[0] - 1):
        return None
    shifted = shifted_plan(previous)
    return shifted if _finite_plan(shifted, n) else None


def solve_problem(result: MPCResult | None, error: str | None, n: int) -> str:
    """What is wrong with a solve ("" for a clean success; a distributed plan with braking
    vehicles is flown but still says what failed)."""
    if error is not None:
        return error
    if result is None:
        return "no result"
    if not result.flyable:
        return str(result.status)
    if not _finite_plan(result, n):
        return NON_FINITE
    return "" if result.success else str(result.status)


def decide(result: MPCResult | None, *, late: bool, error: str | None, previous: MPCResult | None,
           x0: np.ndarray, limits: Limits, dt: float, previous_age: int = 0,
           max_age: int = 10, obstacles: Sequence[Cylinder | Prism] = (),
           clear_m: float = 0.0) -> Decision:
    """Inputs for this tick (see the module docstring for the policy).

    ``result``/``error``: this tick's solve (``error`` when it raised or was refused), ignored
    when ``late``; ``previous``/``previous_age``: the plan flown last tick and its shifts."""
    n = x0.shape[0]
    why = "" if late else solve_problem(result, error, n)
    if (not late and error is None and result is not None and result.flyable
            and _finite_plan(result, n)):
        # A distributed plan whose failed vehicles brake in their own corridors is flown
        # whole: the others fly on (MPCResult.braked names those braking).
        braking = ("" if result.success
                   else f"vehicles {list(result.braked)} brake in their corridors")
        return Decision(_clip(np.asarray(result.first_input(), float), limits), result,
                        "solve", braking, failed=not result.success, why=why)
    failed = not late
    reason = LATE if late else failure_text(why)
    shifted = _shift(previous, n, previous_age, max_age)
    if shifted is not None and obstacles and not plan_clear(shifted, obstacles, clear_m, dt):
        return _brake(x0, limits, dt, reason + "; the previous plan runs into an obstacle "
                      "known now: braking", failed, why)
    if shifted is not None:
        return Decision(_clip(np.asarray(shifted.first_input(), float), limits), shifted,
                        "shifted", reason, previous_age + 1, failed, why)
    return _brake(x0, limits, dt, reason + "; no usable previous plan: braking", failed, why)


def _brake(x0: np.ndarray, limits: Limits, dt: float, reason: str, failed: bool,
           why: str) -> Decision:
    u = np.asarray(braking_input(x0, limits, dt), dtype=float)
    if not np.all(np.isfinite(u)):
        u = np.zeros_like(x0[:, :3])
    return Decision(_clip(u, limits), None, "brake", reason, failed=failed, why=why)


def decide_for(cfg: MPCConfig, result: MPCResult | None, *, late: bool, error: str | None,
               previous: MPCResult | None, previous_age: int, x0: np.ndarray,
               obstacles: Sequence[Cylinder | Prism] = ()) -> Decision:
    """:func:`decide` with the policy's parameters taken from the controller settings: a plan
    is shifted at most C (``control_horizon``) times and must keep ``r_drone`` from the
    obstacles known now. The live loop and ``simulate`` both call this."""
    return decide(result, late=late, error=error, previous=previous, x0=x0, limits=cfg.limits,
                  dt=cfg.dt, previous_age=previous_age, max_age=cfg.control_horizon,
                  obstacles=obstacles, clear_m=cfg.avoidance_params.r_drone)
