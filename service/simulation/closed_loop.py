"""The offline closed loop: sense -> reference window -> MPC solve -> apply the first input.

Every tick (paper Sec. II-C: ``x(k+1) = A x(k) + B u*(k)``, then solve again):

1. the obstacles are moved to their current positions (``at_time``) and those within sensing
   range of at least one drone are handed to the controller (``sensed``) - no prior map;
2. the reference window for steps 0..K starts at the current time;
3. ``FormationMPC.solve`` is warm-started with the previous result;
4. the fallback policy of the live loop decides what is applied
   (:func:`service.control.decision.decide`, the one policy, docs/control.md): the first
   planned input of a successful solve; after a failed one the last good plan shifted by one
   step, for at most ``C`` consecutive shifts and only while it stays clear of the obstacles
   sensed now; then braking until a solve succeeds again. The plant never sees a NaN. A solve
   the core refuses (``ObstacleError``: a drone already within its radius of an obstacle)
   counts as a failure too. Failures and fallbacks by kind are counted.

The controller can be replaced (``controller=``) by anything with the ``solve``/``reset``
interface, which is how the tests inject a failing solver; :func:`make_controller` builds the
centralized or the distributed one by name. A distributed result whose failed vehicles already
brake in their own corridors (``MPCResult.braked``) is flown as it is: only those vehicles brake
(fallback kind ``agent-braking``), the others fly their solved plans.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from service.control.decision import decide_for
from service.control.solver import Solver, takes_option
from service.heading import heading_profile
from service.mpc import (
    FormationMPC,
    MPCResult,
    ObstacleError,
    at_time,
    desired_states,
    sensed,
)
from service.reference import reference_window

from .metrics import fleet_metrics
from .plant import Plant, Trajectory

if TYPE_CHECKING:
    from service.scenario import Scenario

__all__ = ["CONTROLLERS", "Controller", "SimulationResult", "make_controller", "simulate"]

#: Controller kinds :func:`make_controller` builds.
CONTROLLERS: tuple[str, ...] = ("centralized", "distributed")


#: What the closed loop flies: the live loop's solver interface (one Protocol for both).
Controller = Solver

#: Fallback kind per tick in SimulationResult.fallbacks, by the decision's source.
FALLBACK_KINDS = {"solve": "none", "shifted": "shifted", "brake": "braking"}


@dataclass(frozen=True)
class SimulationResult:
    """One closed-loop run. Arrays are indexed by tick; ``states`` includes the final state."""

    scenario: str
    method: str
    formation: str
    times: np.ndarray  # (T + 1,) s
    states: np.ndarray  # (T + 1, N, 6) true states at the ticks
    inputs: np.ndarray  # (T, N, 3) applied inputs
    plans: np.ndarray  # (T, K + 1, N, 6) the plan behind each applied input
    desired: np.ndarray  # (T + 1, N, 3) desired formation positions (Eq. 3)
    reference: np.ndarray  # (T + 1, 3) reference point
    fallbacks: tuple[str, ...]  # per tick: "none" | "shifted" | "braking"
    statuses: tuple[str, ...]  # per tick solver status
    solve_times_s: np.ndarray  # (T,) s, NaN where the core refused to plan
    trajectory: Trajectory  # exact piecewise-quadratic trajectory (sub-steps)
    obstacles: tuple[Any, ...]  # as defined at t = 0
    offsets: np.ndarray  # (N, 3) formation offsets (body frame), for drawing the shape
    metrics: dict[str, Any] = field(default_factory=dict)


def make_controller(scenario: Scenario, kind: str = "centralized", *, engine: str = "local",
                    workers: int | None = None, ray_address: str | None = None) -> Solver:
    """The scenario's controller: ``centralized`` (one FormationMPC) or ``distributed``
    (one QP per vehicle, :class:`service.mpc.distributed.DistributedMPC`, on the ``engine``
    ``local``, ``process`` or ``ray`` with ``workers`` processes / actors, Ray at
    ``ray_address``, see service/engines.py). A
    distributed controller holds its engine until its ``close()``."""
    if kind == "centralized":
        return FormationMPC(scenario.mpc, scenario.formation)
    if kind == "distributed":
        from service.engines import engine_factory
        from service.mpc.distributed import DistributedMPC

        return DistributedMPC(scenario.mpc, scenario.formation,
                              engine=engine_factory(engine, workers, ray_address))
    raise ValueError(f"unknown controller {kind!r} (known: {', '.join(CONTROLLERS)})")


def simulate(
    scenario: Scenario,
    *,
    controller: Solver | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run ``scenario`` in closed loop for ``scenario.duration_s``; see the module docstring."""
    cfg = scenario.mpc
    dt, horizon = cfg.dt, cfg.horizon
    ctrl: Solver = controller or FormationMPC(cfg, scenario.formation)
    ctrl.reset()
    plant = Plant(scenario.plant, scenario.initial_states, dt, seed=scenario.seed)
    n = scenario.n_drones
    warm_up_s = _warm_up(ctrl, scenario, plant.measure(), np.zeros((n, 3)))
    ticks = round(scenario.duration_s / dt)
    # The formation turns as the service turns it (service.heading), for the solves and the
    # metrics alike, so offline runs and flights stay comparable.
    heading = heading_profile(scenario.reference, scenario.formation.offsets, cfg.limits.a_max)
    if heading is not None and not takes_option(ctrl, "rotations"):
        heading = None
    u_prev = np.zeros((n, 3))
    warm: MPCResult | None = None
    backup: MPCResult | None = None  # the plan to shift when a solve fails
    inputs = np.zeros((ticks, n, 3))
    plans = np.zeros((ticks, horizon + 1, n, 6))
    states = [plant.x.copy()]
    solve_times = np.full(ticks, np.nan)  # NaN where the core refused to solve
    fallbacks: list[str] = []
    statuses: list[str] = []
    failures = 0
    age = 0  # shifts of the plan in backup since it was solved
    agent_max = np.full(ticks, np.nan)  # distributed: the slowest vehicle's solve per tick
    braked_vehicles = 0  # distributed: vehicle-ticks flown on a vehicle's own braking plan
    for k in range(ticks):
        t = k * dt
        x_meas = plant.measure()
        now = [at_time(o, t) for o in scenario.obstacles]
        visible = sensed(now, x_meas[:, :3], cfg.avoidance_params.sensing_range)
        ref_pos, ref_vel = reference_window(scenario.reference, t, dt, horizon)
        error: str | None = None
        options = ({} if heading is None else
                   {"rotations": heading.rotations(t + dt * np.arange(horizon + 1))})
        try:
            result: MPCResult | None = ctrl.solve(x_meas, u_prev, ref_pos, ref_vel, visible,
                                                  warm=warm, **options)
        except ObstacleError as err:
            # The core refuses to plan from inside an obstacle's radius (a drone already in
            # contact): that tick fails and the fallback flies, the run goes on and is scored.
            result, error = None, f"refused: {err}"
            statuses.append(error)
        if result is not None:
            solve_times[k] = result.solve_time_s
            statuses.append(result.status)
            if result.agent_solve_times_s is not None and len(result.agent_solve_times_s):
                agent_max[k] = float(np.max(result.agent_solve_times_s))
        decision = decide_for(cfg, result, late=False, error=error, previous=backup,
                              previous_age=age, x0=x_meas, obstacles=visible)
        kind = FALLBACK_KINDS[decision.source]
        if decision.failed:
            failures += 1
        if decision.source == "solve" and result is not None and result.braked:
            # Distributed: the failed vehicles brake inside their corridors, the rest fly.
            kind = "agent-braking"
            braked_vehicles += len(result.braked)
        # The next solve is warm-started from the plan flown (a failed solve is none), as the
        # live loop does.
        warm = backup = decision.plan
        age = decision.age
        u = decision.inputs
        fallbacks.append(kind)
        plan = backup.x if backup is not None else None
        if plan is not None and plan.shape == plans.shape[1:]:
            plans[k] = plan
        else:
            plans[k] = np.nan
        inputs[k] = u
        plant.step(u)
        states.append(plant.x.copy())
        u_prev = u
        if progress is not None:
            progress(k + 1, ticks)

    times = dt * np.arange(ticks + 1)
    ref_pos, ref_vel = scenario.reference.sample(times)
    # One call over the whole run, so rests keep the last heading exactly as the MPC holds it.
    rotations = None if heading is None else heading.rotations(times)
    desired = desired_states(scenario.formation, ref_pos, ref_vel, rotations=rotations)[..., :3]
    trajectory = plant.trajectory()
    state_array = np.array(states)
    counts = Counter(fallbacks)
    metrics = fleet_metrics(
        trajectory=trajectory,
        tick_times=times,
        tick_states=state_array,
        desired_positions=desired,
        inputs=inputs,
        dt=dt,
        obstacles=scenario.obstacles,
        r_drone=cfg.avoidance_params.r_drone,
        goal_tolerance_m=scenario.goal_tolerance_m,
        solve_times_s=solve_times[np.isfinite(solve_times)],
        solver_failures=failures,
        fallbacks=counts,
    )
    metrics["warm_up_ms"] = 1e3 * warm_up_s
    if np.any(np.isfinite(agent_max)):
        metrics["agent_solve_ms_max_median"] = 1e3 * float(np.nanmedian(agent_max))
        metrics["fallbacks_agent_braking"] = int(counts.get("agent-braking", 0))
        metrics["agent_braking_vehicle_ticks"] = braked_vehicles
    return SimulationResult(
        scenario=scenario.name,
        method=cfg.avoidance,
        formation=cfg.formation,
        times=times,
        states=state_array,
        inputs=inputs,
        plans=plans,
        desired=desired,
        reference=ref_pos,
        fallbacks=tuple(fallbacks),
        statuses=tuple(statuses),
        solve_times_s=solve_times,
        trajectory=trajectory,
        obstacles=tuple(scenario.obstacles),
        offsets=np.asarray(scenario.formation.offsets, dtype=float),
        metrics=metrics,
    )


def _warm_up(ctrl: Solver, scenario: Scenario, x0: np.ndarray, u0: np.ndarray) -> float:
    """Build the solver before the first tick, as the service does before it flies, so tick
    solve times are what a running controller spends; returns the seconds this took."""
    warm_up = getattr(ctrl, "warm_up", None)
    if warm_up is None:
        return 0.0
    cfg = scenario.mpc
    visible = sensed([at_time(o, 0.0) for o in scenario.obstacles], x0[:, :3],
                     cfg.avoidance_params.sensing_range)
    ref_pos, ref_vel = reference_window(scenario.reference, 0.0, cfg.dt, cfg.horizon)
    t0 = time.perf_counter()
    try:
        warm_up(x0, u0, ref_pos, ref_vel, visible)
    except ObstacleError:
        return 0.0  # the first tick reports it: a start inside an obstacle is a failed tick
    return time.perf_counter() - t0
