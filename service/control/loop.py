"""The control tick: snapshot -> reference -> sensed obstacles -> solve (deadline) -> setpoints.

Scheduling is drift-free: tick k is due at ``start + k * period`` (wall clock); when the loop
falls more than one period behind, the missed ticks are skipped and counted rather than run in
a burst. Time inside the loop is *service time* in simulated seconds
(``(wall - start) * time_scale``), so the MPC step ``dt = 1 / tick_hz`` is the same at any
time scale.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from service.control.decision import decide
from service.control.metrics import LoopMetrics
from service.control.obstacles import ObstacleRecord, ObstacleStore, lost_vehicle_record
from service.control.recovery import recover_start
from service.control.solver import SolveRequest, SolverWorker
from service.mission.plan import FlightPlan
from service.mpc import (
    FormationSpec,
    MPCConfig,
    MPCResult,
    desired_states,
    sensed,
    shifted_plan,
)
from service.mpc.formation import rotations_along
from service.reference import reference_window

Vec3 = tuple[float, float, float]


class Fleet(Protocol):
    """What the loop needs of the bridge."""

    def snapshot(self) -> Mapping[int, Any]: ...
    def send_acceleration(self, sysid: int, accel_ned: Any) -> None: ...
    def send_position_hold(self, sysid: int, position_common_ned: Any) -> None: ...


@dataclass(frozen=True)
class ControlDemand:
    """What the mission wants from this tick."""

    plan: FlightPlan | None = None
    t_ref: float = 0.0                         # reference time for step 0
    send: frozenset[int] = frozenset()         # vehicles whose accelerations go out
    hold: Mapping[int, Vec3] = field(default_factory=dict)   # position keep-alive setpoints


IDLE = ControlDemand()
STALE_AFTER_S = 0.5     # vehicle (simulated) s without a position update: planned around,
                        # not with (at --time-scale X that is 0.5 / X wall s)
LOST_COAST_S = 1.0      # a vehicle gone silent may coast on this long (simulated s)
SPEED_MARGIN = 0.002    # solver states are clipped to (1 - this) * v_max per axis


@dataclass(frozen=True)
class TickReport:
    tick: int
    t: float
    snapshot: Mapping[int, Any]
    sysids: tuple[int, ...]                    # vehicles in the solve
    inputs: dict[int, list[float]]             # what was sent (or computed, in shadow mode)
    plans: dict[int, list[list[float]]]        # predicted positions over the horizon
    ref_position: list[float] | None
    ref_velocity: list[float] | None
    obstacles: list[ObstacleRecord]
    source: str | None                         # solve | shifted | brake | None (no solve)
    warnings: list[dict[str, object]]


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


def _vehicle_usable(state: Any) -> bool:
    return (state is not None and not state.lost and state.position is not None
            and state.velocity is not None)


class ControlLoop:
    def __init__(self, *, fleet: Fleet, demand: Callable[[float, Mapping[int, Any]], ControlDemand],
                 obstacles: ObstacleStore, mpc_config: Callable[[], MPCConfig],
                 worker: SolverWorker, tick_hz: float = 10.0, time_scale: float = 1.0,
                 deadline_fraction: float = 0.8,
                 on_tick: Callable[[TickReport], None] = lambda r: None,
                 on_event: Callable[[str, str, str, int | None], None] = lambda *a: None,
                 shadow: bool = False, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep) -> None:
        self.fleet = fleet
        self.demand = demand
        self.obstacles = obstacles
        self.mpc_config = mpc_config
        self.worker = worker
        self.tick_hz = tick_hz
        self.time_scale = time_scale
        self.dt = 1.0 / tick_hz
        self.wall_period = 1.0 / (tick_hz * time_scale)
        self.deadline_s = deadline_fraction * self.wall_period
        self.on_tick = on_tick
        self.on_event = on_event
        self.shadow = shadow
        self.clock = clock
        self.sleep = sleep
        self.stale_after_s = STALE_AFTER_S
        self.metrics = LoopMetrics(tick_hz=tick_hz, deadline_ms=self.deadline_s * 1e3)
        self._start = clock()
        self._plan: MPCResult | None = None
        self._plan_age = 0
        self._plan_ids: tuple[int, ...] = ()
        self._u_prev: dict[int, np.ndarray] = {}
        self._failures = 0
        self._last_tick_wall: float | None = None
        self._late_tick: tuple[int, tuple[int, ...]] | None = None
        self._hold_rot: np.ndarray | None = None
        self._hold_key: tuple[Any, ...] | None = None
        self._cuts: dict[str, Any] = {}      # obstacles cut back last tick (recovery), by id

    def now(self) -> float:
        """Service time, simulated seconds."""
        return (self.clock() - self._start) * self.time_scale

    async def run(self) -> None:
        k = 0
        while True:
            due = self._start + k * self.wall_period
            delay = due - self.clock()
            if delay > 0:
                await self.sleep(delay)
            wall = self.clock()
            behind = int((wall - due) // self.wall_period)
            if behind >= 1:
                self.metrics.skipped_ticks += behind
                k += behind
                due = self._start + k * self.wall_period
            self.metrics.jitter_ms.add(max(0.0, wall - due) * 1e3)
            if self._last_tick_wall is not None:
                self.metrics.period_ms.add((wall - self._last_tick_wall) * 1e3)
            self._last_tick_wall = wall
            await self.step()
            k += 1

    @staticmethod
    def _age(state: Any, mono: float) -> float:
        last = getattr(state, "last_position_time", None)
        return 0.0 if last is None else mono - last

    def _stale_obstacle(self, state: Any, t: float, mono: float, cfg: MPCConfig) -> ObstacleRecord:
        p = cfg.avoidance_params
        t_seen = t - self._age(state, mono) * self.time_scale
        rec = lost_vehicle_record(state.sysid, state.position, state.velocity,
                                  2.0 * p.r_drone + p.margin, t_seen, LOST_COAST_S)
        return rec.at(t)

    def _adopt_late_result(self, sysids: tuple[int, ...]) -> None:
        """A solve that missed its deadline but has landed since: its plan, advanced to now,
        is fresher than shifting an older one further."""
        late = self.worker.take_late()
        if late is None or self._late_tick is None:
            return
        self.metrics.solve_ms.add(late.elapsed_s * 1e3)   # late ones count in the statistics
        tick, ids = self._late_tick
        self._late_tick = None
        result = late.result
        if result is None or not result.success or ids != sysids:
            return
        plan: MPCResult | None = result
        age = self.metrics.ticks - tick - 1
        if age + 1 >= result.u.shape[0]:
            return
        for _ in range(age):
            plan = shifted_plan(plan) if plan is not None else None
        if plan is not None and np.all(np.isfinite(plan.u)) and np.all(np.isfinite(plan.x)):
            self._plan = plan
            self._plan_age = age
            self._plan_ids = sysids

    def _forget_plan(self) -> None:
        self._plan = None
        self._plan_age = 0
        self._plan_ids = ()
        self._failures = 0

    async def step(self) -> TickReport:
        """One control tick (also called directly by tests)."""
        t = self.now()
        snap = self.fleet.snapshot()
        demand = self.demand(t, snap)
        if not self.shadow:
            for sysid, pos in demand.hold.items():
                self.fleet.send_position_hold(sysid, pos)
        plan = demand.plan
        mono = time.monotonic()
        cfg = replace(self.mpc_config(), dt=self.dt)
        candidates = [s for s in (plan.sysids if plan else ()) if _vehicle_usable(snap.get(s))]
        sysids = tuple(s for s in candidates
                       if self._age(snap[s], mono) * self.time_scale <= self.stale_after_s)
        obstacles_now = self.obstacles.list(t)
        known_lost = self.obstacles.lost_sysids()
        for s in candidates:
            if s not in sysids and s not in known_lost:
                # Telemetry stopped but the link is not yet declared lost: fly around where it
                # must be now rather than plan with a frozen state.
                obstacles_now.append(self._stale_obstacle(snap[s], t, mono, cfg))
        report = TickReport(self.metrics.ticks, t, snap, sysids, {}, {}, None, None,
                            obstacles_now, None, [])
        if plan is None or not sysids:
            self._forget_plan()
            self.metrics.ticks += 1
            self.on_tick(report)
            return report

        x0 = np.array([[*snap[s].position, *snap[s].velocity] for s in sysids], float)
        x0_solve = clip_speed(x0, cfg.limits.v_max)
        u_prev = np.array([self._u_prev.get(s, np.zeros(3)) for s in sysids], float)
        ref_pos, ref_vel = reference_window(plan.reference, demand.t_ref, cfg.dt, cfg.horizon)
        offsets = plan.offsets_for(sysids)
        formation = FormationSpec(offsets=offsets)
        mpc_obstacles = [rec.to_mpc() for rec in obstacles_now]
        visible_list = sensed(mpc_obstacles, x0[:, :3], cfg.avoidance_params.sensing_range)
        cuts: dict[str, Any] = {}
        recovered, notes = recover_start(list(visible_list), x0[:, :3],
                                         cfg.avoidance_params.r_drone,
                                         cfg.avoidance_params.margin, self._cuts, cuts)
        self._cuts = cuts
        for note in notes:
            self.on_event("fallback", note, "warning", None)
        visible = tuple(recovered)
        if sysids != self._plan_ids:
            self._forget_plan()   # a plan for another vehicle set cannot be shifted onto this one
        self._adopt_late_result(sysids)
        key = (cfg, sysids, offsets.tobytes())
        request = SolveRequest(key, cfg, formation, x0_solve, u_prev, ref_pos, ref_vel, visible,
                               self._plan)
        late = False
        outcome = None
        if self.worker.busy:
            # Last tick's solve is still running: wait for it within this tick's deadline and
            # fly its plan (one step old) rather than shift an older one further.
            late = True
            if await self.worker.wait_pending(self.deadline_s):
                self._adopt_late_result(sysids)
        else:
            outcome = await self.worker.solve(request, self.deadline_s)
            if outcome is None:
                late = True
                self._late_tick = (self.metrics.ticks, sysids)
            else:
                self.metrics.solve_ms.add(outcome.elapsed_s * 1e3)
        result = outcome.result if outcome else None
        error = outcome.error if outcome else None
        finite = (result is not None and bool(np.all(np.isfinite(result.u)))
                  and bool(np.all(np.isfinite(result.x))))
        failed = not late and (result is None or not result.success or not finite)
        if failed and error is None and result is not None and result.success:
            error = "solver returned a non-finite plan"

        if late:
            self.metrics.late_solves += 1
        if failed:
            self.metrics.solver_failures += 1
            self._failures += 1
            why = error or (result.status if result is not None else "no result")
            self.on_event("solver_failure", f"solve failed: {why}", "warning", None)
        elif not late:
            self._failures = 0
        decision = decide(result, late=late, error=error, previous=self._plan, x0=x0,
                          limits=cfg.limits, dt=cfg.dt, previous_age=self._plan_age,
                          max_age=cfg.control_horizon, obstacles=visible,
                          clear_m=cfg.avoidance_params.r_drone)
        if decision.source == "shifted":
            self.metrics.shifted += 1
        elif decision.source == "brake":
            self.metrics.brake += 1
        if decision.source != "solve":
            self.on_event("fallback", f"{decision.source}: {decision.reason}", "warning", None)
        elif decision.reason:  # distributed: some vehicles brake in their corridors
            self.on_event("fallback", f"agent braking: {decision.reason}", "warning", None)
        self._plan = decision.plan
        self._plan_age = decision.age
        self._plan_ids = sysids if decision.plan is not None else ()

        inputs: dict[int, list[float]] = {}
        for i, s in enumerate(sysids):
            u = decision.inputs[i]
            inputs[s] = [float(v) for v in u]
            if s in demand.send or self.shadow:
                self._u_prev[s] = u
                if not self.shadow:
                    self.fleet.send_acceleration(s, (float(u[0]), float(u[1]), float(u[2])))
        plans: dict[int, list[list[float]]] = {}
        if decision.plan is not None:
            xs = np.asarray(decision.plan.x)
            for i, s in enumerate(sysids):
                plans[s] = xs[:, i, :3].round(3).tolist()

        positions = x0[:, :3]
        silent = {s: tuple(snap[s].position) for s in (plan.sysids if plan else ())
                  if s not in sysids and s in snap and snap[s].position is not None}
        scored = [rec.to_mpc() for rec in obstacles_now if rec.source != "lost_vehicle"]
        warnings = self.metrics.update_safety(sysids, positions, scored, silent)
        for what in self.metrics.new_collisions:
            self.on_event("collision", what, "error", None)
        # Mirror the core's heading hold (Eq. 3 is undefined at rest / climbing vertically).
        if key != self._hold_key:
            self._hold_rot, self._hold_key = None, key
        rots = rotations_along(ref_vel, self._hold_rot)
        desired = desired_states(formation, ref_pos[:1], ref_vel[:1], self._hold_rot)[0, :, :3]
        self._hold_rot = rots[min(1, len(rots) - 1)]
        self.metrics.formation_error_m = float(np.linalg.norm(positions - desired, axis=1).mean())
        self.metrics.ticks += 1
        report = replace(report, inputs=inputs, plans=plans, ref_position=ref_pos[0].tolist(),
                         ref_velocity=ref_vel[0].tolist(), source=decision.source,
                         warnings=warnings)
        self.on_tick(report)
        return report
