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
* a solve cut short by its time budget (``truncated``) counts as fresh only if it passes
  :func:`plan_check` (every pair, every obstacle known now, finite, the boxes); else it failed;
* a late or failed solve -> the last good plan shifted by one more step (``shifted_plan``; by
  the steps the last tick period spans in a loop whose ticks come late, ``elapsed_steps``) while
  (a) it has been shifted at most ``max_age`` times (the control horizon C: the inputs flown are
  then all optimised ones; beyond C a move-blocked plan only repeats its last input, which nobody
  optimised for the obstacles now in view), (b) it still has a step of its own left (K - 1),
  (c) its predicted positions keep ``clear_m`` from every obstacle known now (one lost or
  appeared since it was made), and (d) braking along its path from the next tick would add a
  deceleration of at most ``BRAKING_SHARE`` of the acceleration box;
* otherwise braking along the last good plan's path (``path_braking_plan``: one time scaling
  of the one solve's plan for the whole fleet down to rest, then its stopping point held; every
  pair stays as far apart as the plan had it, docs/service.md "When solves fail") until a solve
  succeeds again;
* only without any finite plan to brake along: per-axis braking (``braking_input``:
  deceleration toward rest within the acceleration box, no overshoot past zero speed; not safe
  by construction, each vehicle brakes along its own velocity). (A tick that cannot run at all
  flies the autopilot's position hold instead: ControlLoop.hold_controlled and the watchdog.)

The shifted and the braking plans are flown with a feedback toward their own states
(:func:`tracked`), so wind and lag do not carry the vehicles off the plan's positions.

Success and finiteness are checked here and only here; every input leaves finite and clipped
to the acceleration box.
"""

from __future__ import annotations

import math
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
from service.mpc.controller import (  # the core's own tolerances for a cut-short plan
    TRUNCATED_BOX_TOL_M,
    TRUNCATED_MARGIN_FRACTION,
    TRUNCATED_SPEED_TOL,
)
from service.mpc.fallback import BrakingPlan, path_braking_plan

Source = Literal["solve", "shifted", "brake"]

NON_FINITE = "solver returned a non-finite plan"
LATE = "solve missed its deadline"
BRAKING_PATH = "braking along the last good plan's path"
HOLDING_STOP = "holding the last good plan's stopping point"

#: Feedback (kp 1/s^2, kv 1/s) pulling a fallback plan's vehicles onto its states, and the
#: share of a_max the correction may take.
TRACKING = (4.0, 4.0)
TRACKING_SHARE = 0.5
#: The fleet shifts its plan only while braking along the path from the next tick would add a
#: deceleration of at most this share of a_max (the rest: the feedback, against wind and lag).
BRAKING_SHARE = 0.75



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


def _shift(previous: MPCResult | None, n: int, age: int, max_age: int,
           steps: int = 1) -> MPCResult | None:
    # shifted_plan repeats the last input forever; a plan is only trusted for max_age steps.
    if previous is None or not _finite_plan(previous, n):
        return None
    if age + steps > min(max_age, previous.u.shape[0] - 1):
        return None
    shifted = _advanced(previous, steps)
    return shifted if shifted is not None and _finite_plan(shifted, n) else None


def _advanced(plan: MPCResult | None, steps: int) -> MPCResult | None:
    """``plan`` shifted ``steps`` steps (a braking plan advanced along its path)."""
    for _ in range(steps):
        if plan is None:
            return None
        plan = shifted_plan(plan)
    return plan


def elapsed_steps(hold_s: float | None, dt: float) -> int:
    """Plan steps since the last tick's inputs went out: 1 at the tick rate; more in a loop
    whose ticks come late (its last period ``hold_s``), where one step per tick would fly a
    fallback plan behind the time it was made for (live swarm64 on a loaded machine: ticks of
    0.2-0.7 s against dt 0.1 s)."""
    if hold_s is None or not math.isfinite(hold_s) or not dt > 0:
        return 1
    return max(1, round(hold_s / dt))


def tracked(plan: MPCResult, x0: np.ndarray, limits: Limits,
            gains: tuple[float, float] = TRACKING) -> np.ndarray:
    """The first input of a fallback ``plan`` with a feedback toward its state for now
    (``plan.x[0]``): ``u0 + kp (p_plan - p) + kv (v_plan - v)``, the correction within
    ``TRACKING_SHARE`` of ``a_max``. Flown open loop, a plan drifts with wind, drag and lag;
    pulled back onto its own states, the vehicles stay where the verified plan has them."""
    u0 = np.asarray(plan.first_input(), float)
    kp, kv = gains
    if kp == 0.0 and kv == 0.0:
        return u0
    target = np.asarray(plan.x, float)[0]
    state = np.where(np.isfinite(x0), x0, target)
    fix = kp * (target[:, :3] - state[:, :3]) + kv * (target[:, 3:6] - state[:, 3:6])
    cap = TRACKING_SHARE * limits.a_max
    return np.asarray(u0 + np.clip(fix, -cap, cap))


def plan_check(result: MPCResult, limits: Limits, r_drone: float, margin: float,
               obstacles: Sequence[Cylinder | Prism], dt: float) -> str:
    """What keeps a plan the solver did not finish (``truncated``) from being flown ("" when
    nothing does): every pair's centres at least ``2 r_drone + TRUNCATED_MARGIN_FRACTION * margin``
    apart and every drone ``r_drone`` + that share of the margin clear of every obstacle known
    now at each step 1..K, the speed box (within ``TRUNCATED_SPEED_TOL``) and the position
    box. The solver checks its own pairs and obstacles (the reachable ones); this one checks
    them all, against the obstacles as known when the plan is flown."""
    x = np.asarray(result.x, float)
    if not np.all(np.isfinite(x)) or not np.all(np.isfinite(np.asarray(result.u, float))):
        return NON_FINITE
    steps = x[1:]
    speed = float(np.max(np.abs(steps[:, :, 3:6]), initial=0.0))
    if speed > limits.v_max * (1.0 + TRUNCATED_SPEED_TOL):
        return f"cut-short plan exceeds v_max ({speed:.2f} m/s > {limits.v_max:.2f})"
    lo = np.asarray(limits.p_min) - TRUNCATED_BOX_TOL_M
    hi = np.asarray(limits.p_max) + TRUNCATED_BOX_TOL_M
    if np.any(steps[:, :, :3] < lo) or np.any(steps[:, :, :3] > hi):
        return "cut-short plan leaves the position box"
    keep = TRUNCATED_MARGIN_FRACTION * margin
    n = x.shape[1]
    if n >= 2:
        i, j = np.triu_indices(n, 1)
        d = np.linalg.norm(steps[:, i, :3] - steps[:, j, :3], axis=-1)
        worst = int(np.argmin(d))
        s, p = np.unravel_index(worst, d.shape)
        if float(d[s, p]) < 2.0 * r_drone + keep:
            return (f"cut-short plan brings drones {int(i[p])} and {int(j[p])} within "
                    f"{float(d[s, p]):.2f} m at step {int(s) + 1} (< 2 r_drone + "
                    f"{keep:.2f} m = {2.0 * r_drone + keep:.2f})")
    if obstacles and not plan_clear(result, obstacles, r_drone + keep, dt):
        return f"cut-short plan comes within r_drone + {keep:.2f} m of an obstacle known now"
    return ""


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
           clear_m: float = 0.0, r_drone: float | None = None, margin: float = 0.0,
           tracking: tuple[float, float] = TRACKING, hold_s: float | None = None) -> Decision:
    """Inputs for this tick (see the module docstring for the policy).

    ``result``/``error``: this tick's solve (``error`` when it raised or was refused), ignored
    when ``late``; ``previous``/``previous_age``: the plan flown last tick and its shifts.
    ``r_drone``/``margin``: the plan check of a cut-short plan (``plan_check``; None: none);
    ``tracking``: the fallback plans' feedback gains (kp, kv); ``hold_s``: how long these
    inputs will be held, when longer than ``dt`` (a loop whose ticks come late)."""
    n = x0.shape[0]
    why = "" if late else solve_problem(result, error, n)
    cut = ""
    if (not why and not late and result is not None and result.truncated
            and r_drone is not None):
        # The solver ran out of time: its best iterate flies only if it passes the check.
        cut = why = plan_check(result, limits, r_drone, margin, obstacles, dt)
    if (not late and not cut and error is None and result is not None and result.flyable
            and _finite_plan(result, n)):
        # A distributed plan whose failed vehicles brake in their own corridors is flown
        # whole: the others fly on (MPCResult.braked names those braking).
        braking = ("" if result.success
                   else f"vehicles {list(result.braked)} brake in their corridors")
        return Decision(_clip(np.asarray(result.first_input(), float), limits), result,
                        "solve", braking, failed=not result.success, why=why)
    failed = not late
    reason = LATE if late else failure_text(why)
    steps = elapsed_steps(hold_s, dt)
    fly = _fallback_plan(previous, n, previous_age, max_age, limits, dt, obstacles, clear_m,
                         steps)
    if isinstance(fly, str):
        # Per-axis braking is deadbeat (-v / dt): held for more than 2 dt it reverses the
        # velocity by more than it removes. A starved loop holds its inputs for its tick period
        # (live swarm64 on a loaded machine: 0.3-0.5 s, the braking flipping between +-a_max
        # on the stubs' noisy velocities), so it brakes over the hold instead.
        hold = dt if hold_s is None or not math.isfinite(hold_s) else max(dt, hold_s)
        return _brake(x0, limits, hold, f"{reason}; {fly}", failed, why)
    plan, how = fly
    inputs = _clip(tracked(plan, x0, limits, tracking), limits)
    if isinstance(plan, BrakingPlan):
        return Decision(inputs, plan, "brake", f"{reason}; {how}", plan.age, failed, why)
    return Decision(inputs, plan, "shifted", reason, previous_age + steps, failed, why)


def _fallback_plan(previous: MPCResult | None, n: int, age: int, max_age: int, limits: Limits,
                   dt: float, obstacles: Sequence[Cylinder | Prism], clear_m: float,
                   steps: int = 1) -> tuple[MPCResult, str] | str:
    """The plan a failed or late tick flies, and how; or why there is none (then: per-axis
    braking). Every plan returned keeps the whole fleet on one solve's plan at one common plan
    time: the shifted plan (while braking along its path is still possible from the next
    tick), else braking along that path, else (already braking) the braking plan advanced.
    ``steps``: plan steps since ``previous`` was flown (elapsed_steps)."""
    if previous is None or not _finite_plan(previous, n):
        return "no usable previous plan: braking"

    def clear(plan: MPCResult) -> bool:
        return not obstacles or plan_clear(plan, obstacles, clear_m, dt)

    if isinstance(previous, BrakingPlan):
        on = _advanced(previous, steps)
        if on is None or not _finite_plan(on, n):
            return "the braking plan is not finite: braking"
        if not clear(on):
            return "the braking path runs into an obstacle known now: braking"
        assert isinstance(on, BrakingPlan)
        return on, (BRAKING_PATH if on.stop_step > 0 else HOLDING_STOP)
    shifted = _shift(previous, n, age, max_age, steps)
    if shifted is not None and clear(shifted):
        # Shift only while braking along the path can still start next tick with a
        # deceleration the box leaves room for (beyond the plan's own accelerations, which
        # the fleet flies anyway).
        later = path_braking_plan(previous, start=steps + 1, dt=dt)
        if later is not None and later.decel_m_s2 <= BRAKING_SHARE * limits.a_max:
            return shifted, "shifted"
    now = path_braking_plan(previous, start=steps, dt=dt)
    if now is None or not _finite_plan(now, n):
        return "no solved step of the previous plan left: braking"
    if not clear(now):
        return "the previous plan runs into an obstacle known now: braking"
    return now, BRAKING_PATH


def _brake(x0: np.ndarray, limits: Limits, dt: float, reason: str, failed: bool,
           why: str) -> Decision:
    # The last resort, not safe by construction (each vehicle brakes along its own velocity):
    # only without a finite plan of a solve to brake along.
    u = np.asarray(braking_input(x0, limits, dt), dtype=float)
    if not np.all(np.isfinite(u)):
        u = np.zeros_like(x0[:, :3])
    return Decision(_clip(u, limits), None, "brake", reason, failed=failed, why=why)


def decide_for(cfg: MPCConfig, result: MPCResult | None, *, late: bool, error: str | None,
               previous: MPCResult | None, previous_age: int, x0: np.ndarray,
               obstacles: Sequence[Cylinder | Prism] = (), hold_s: float | None = None
               ) -> Decision:
    """:func:`decide` with the policy's parameters taken from the controller settings: a plan
    is shifted at most C (``control_horizon``) times and must keep ``r_drone`` from the
    obstacles known now. The live loop and ``simulate`` both call this."""
    ap = cfg.avoidance_params
    return decide(result, late=late, error=error, previous=previous, x0=x0, limits=cfg.limits,
                  dt=cfg.dt, previous_age=previous_age, max_age=cfg.control_horizon,
                  obstacles=obstacles, clear_m=ap.r_drone, r_drone=ap.r_drone,
                  margin=ap.margin, tracking=TRACKING, hold_s=hold_s)
