"""What the tick sends: a fresh plan, the previous plan shifted, or braking.

Pure functions of the solve outcome and the previous plan, so the policy is testable without a
loop or a solver:

* fresh, successful, finite solve -> its first input;
* late or failed solve -> the last good plan shifted by one more step (``shifted_plan``), for
  at most ``max_age`` steps (the control horizon C: beyond it the plan only repeats its last
  input, which nobody optimised for the obstacles now in view); then braking
  (``braking_input``) until a solve succeeds. The same policy as the offline closed loop
  (service.simulation), with one check the live loop needs on top: a shifted plan is flown
  only while it stays clear of the obstacles known *now* (a vehicle lost since it was made).
Every input is checked finite and clipped to the acceleration box before it leaves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from service.mpc import (
    Cylinder,
    Limits,
    MPCResult,
    Prism,
    at_time,
    braking_input,
    clearance,
    shifted_plan,
)

Source = Literal["solve", "shifted", "brake"]


@dataclass(frozen=True)
class Decision:
    inputs: np.ndarray            # (N, 3), finite, within the acceleration box
    plan: MPCResult | None        # the plan the inputs came from (kept for the next tick)
    source: Source
    reason: str                   # why a fallback was used ("" for a fresh solve)
    age: int = 0                  # steps the plan has been shifted since it was solved


def _finite_plan(result: MPCResult | None, n: int) -> bool:
    if result is None:
        return False
    u = np.asarray(result.u)
    x = np.asarray(result.x)
    return (u.ndim == 3 and u.shape[1] == n and u.shape[0] >= 1
            and bool(np.all(np.isfinite(u))) and bool(np.all(np.isfinite(x))))


def _clip(u: np.ndarray, limits: Limits) -> np.ndarray:
    return np.clip(u, -limits.a_max, limits.a_max)


def _brake(x0: np.ndarray, limits: Limits, dt: float, reason: str) -> Decision:
    u = np.asarray(braking_input(x0, limits, dt), dtype=float)
    if not np.all(np.isfinite(u)):
        u = np.zeros_like(x0[:, :3])
    return Decision(_clip(u, limits), None, "brake", reason)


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


def decide(result: MPCResult | None, *, late: bool, error: str | None, previous: MPCResult | None,
           x0: np.ndarray, limits: Limits, dt: float, previous_age: int = 0,
           max_age: int = 10, obstacles: Sequence[Cylinder | Prism] = (),
           clear_m: float = 0.0) -> Decision:
    """Inputs for this tick (see the module docstring for the policy).

    A shifted plan was made without the obstacles that have appeared (or moved) since; it is
    only flown while its predicted positions keep ``clear_m`` from ``obstacles`` as known now,
    else the fleet brakes."""
    n = x0.shape[0]
    if not late and error is None and result is not None and result.flyable:
        if _finite_plan(result, n):
            # A distributed plan whose failed vehicles brake in their own corridors is flown
            # whole: the others fly on (MPCResult.braked names those braking).
            why = ("" if result.success
                   else f"vehicles {list(result.braked)} brake in their corridors")
            return Decision(_clip(np.asarray(result.first_input(), float), limits), result,
                            "solve", why)
        error = "solver returned a non-finite plan"
    if late:
        reason = "solve missed its deadline"
    else:
        reason = error or f"solve failed ({result.status if result is not None else 'no result'})"
    shifted = _shift(previous, n, previous_age, max_age)
    if shifted is not None and obstacles and not plan_clear(shifted, obstacles, clear_m, dt):
        return _brake(x0, limits, dt, reason + "; the previous plan runs into an obstacle "
                      "known now: braking")
    if shifted is not None:
        return Decision(_clip(np.asarray(shifted.first_input(), float), limits), shifted,
                        "shifted", reason, previous_age + 1)
    return _brake(x0, limits, dt, reason + "; no usable previous plan: braking")
