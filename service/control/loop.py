"""The control tick: a pipeline of small stages, each in its own module and testable alone.

    snapshot (control.snapshot) -> demand (the mission's callable) -> holds (control.dispatch)
    -> obstacles (control.sensing) -> start state (control.start) -> request (control.request)
    -> solve (SolverWorker, off the event loop) -> decide (control.decision, the one fallback
    policy) -> send (control.dispatch) -> report (control.report)

The fleet is read once per tick, each obstacle converted once and its clearance to the fleet
computed once, and the controller settings and formation are rebuilt only when they change.

Scheduling is drift-free: tick k is due at ``start + k * period`` (wall clock); when the loop
falls more than one period behind, the missed ticks are skipped and counted rather than run in
a burst. Time inside the loop is *service time* in simulated seconds
(``(wall - start) * time_scale``), so the MPC step ``dt = 1 / tick_hz`` is the same at any
time scale.

Supervision: ``run`` never ends on an exception. A tick that raises is caught, counted
(``loop_errors``, ``last_error``), reported as an event, and that tick flies the safe fallback:
a position hold at where each controlled vehicle was when the trouble started (never NaN). The
:class:`service.control.watchdog.Watchdog` covers the case where the loop cannot tick at all.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from service.control.decision import Decision, decide_for
from service.control.demand import IDLE, ControlDemand, Fleet, Vec3, VehicleView
from service.control.dispatch import TickError, plans_of, send_holds, send_inputs
from service.control.identification import VehicleModels
from service.control.memory import PlanMemory
from service.control.metrics import LoopMetrics
from service.control.obstacles import ObstacleStore
from service.control.overload import OverloadMonitor
from service.control.prediction import position_uncertainty_m
from service.control.report import (
    FormationError,
    TickReport,
    score_safety,
    silent_positions,
    watched,
)
from service.control.request import SetupCache, clip_speed, solve_key, solve_request
from service.control.sensing import LOST_COAST_S, converted, for_solve, gather, scored
from service.control.snapshot import (
    STALE_AFTER_S,
    Snapshot,
    finite3,
    select,
    usable_vehicles,
)
from service.control.solver import Obstacle, SolveOutcome, SolveRequest, SolverWorker
from service.control.start import StartState
from service.mpc import MPCConfig

__all__ = ["IDLE", "LOST_COAST_S", "ControlDemand", "ControlLoop", "Fleet", "LoopDeps",
           "LoopHooks", "LoopSettings", "TickError", "TickReport", "clip_speed", "solve_key"]

RECENT_S = 10.0         # wall s: the window of "recent" loop errors / solver failures (health)
ERROR_TEXT_MAX = 300    # characters of an exception message kept in last_error

DemandSource = Callable[[float, Mapping[int, VehicleView]], ControlDemand]
EventSink = Callable[[str, str, str, int | None], None]


@dataclass(frozen=True)
class LoopSettings:
    """How the loop ticks (fixed for its life, but for ``shadow``: see ``ControlLoop.fly``)."""

    tick_hz: float = 10.0
    time_scale: float = 1.0
    deadline_fraction: float = 0.8    # of the wall period, for a solve
    shadow: bool = False              # compute and report, send nothing
    stale_after_s: float = STALE_AFTER_S

    @property
    def dt(self) -> float:
        return 1.0 / self.tick_hz

    @property
    def wall_period(self) -> float:
        return 1.0 / (self.tick_hz * self.time_scale)

    @property
    def deadline_s(self) -> float:
        return self.deadline_fraction * self.wall_period


def _keep_on() -> bool:
    return True


@dataclass
class LoopDeps:
    """What the loop works with."""

    fleet: Fleet
    demand: DemandSource
    obstacles: ObstacleStore
    mpc_config: Callable[[], MPCConfig]
    worker: SolverWorker
    models: VehicleModels | None = None        # identified responses (None: as planned)
    delay_compensation: Callable[[], bool] = _keep_on
    state_estimation: Callable[[], bool] = _keep_on
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], Awaitable[None]] = asyncio.sleep


def _no_report(report: TickReport) -> None:
    return None


def _no_event(kind: str, message: str, level: str, vehicle: int | None) -> None:
    return None


@dataclass
class LoopHooks:
    on_tick: Callable[[TickReport], None] = _no_report
    on_event: EventSink = _no_event


@dataclass
class Supervision:
    """What the health report and the watchdog read (wall clock, the loop's clock)."""

    last_good_tick_wall: float | None = None   # last tick that completed
    last_tick_wall: float | None = None
    error_walls: deque[float] = field(default_factory=lambda: deque(maxlen=1000))
    solver_failure_walls: deque[float] = field(default_factory=lambda: deque(maxlen=1000))
    fallback_hold: dict[int, Vec3] | None = None   # latched while ticks fail


def describe_error(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= ERROR_TEXT_MAX else text[:ERROR_TEXT_MAX] + "..."


class ControlLoop:
    def __init__(self, deps: LoopDeps, settings: LoopSettings | None = None,
                 hooks: LoopHooks | None = None) -> None:
        self.settings = settings or LoopSettings()
        hooks = hooks or LoopHooks()
        self.fleet = deps.fleet
        self.demand = deps.demand
        self.obstacles = deps.obstacles
        self.mpc_config = deps.mpc_config
        self.worker = deps.worker
        self.clock = deps.clock
        self.sleep = deps.sleep
        self.on_tick = hooks.on_tick
        self.on_event = hooks.on_event
        self.shadow = self.settings.shadow
        self.metrics = LoopMetrics(tick_hz=self.settings.tick_hz,
                                   deadline_ms=self.settings.deadline_s * 1e3)
        self.start_state = StartState(deps.models, deps.delay_compensation, deps.state_estimation)
        self.memory = PlanMemory()
        self.setups = SetupCache(self.settings.dt)
        self.formation_error = FormationError()
        self.supervision = Supervision()
        self.overload = OverloadMonitor()
        self.running = False
        self._start = self.clock()
        self._last_demand: ControlDemand = IDLE

    # ---- settings, read-only views -------------------------------------------------------
    @property
    def time_scale(self) -> float:
        return self.settings.time_scale

    @property
    def dt(self) -> float:
        return self.settings.dt

    @property
    def wall_period(self) -> float:
        return self.settings.wall_period

    @property
    def deadline_s(self) -> float:
        return self.settings.deadline_s

    @property
    def models(self) -> VehicleModels | None:
        return self.start_state.models

    @property
    def lead_s(self) -> float:
        """Last tick's prediction lead (0 when delay compensation is off)."""
        return self.start_state.lead_s

    @property
    def last_good_tick_wall(self) -> float | None:
        return self.supervision.last_good_tick_wall

    @property
    def error_walls(self) -> deque[float]:
        return self.supervision.error_walls

    @property
    def solver_failure_walls(self) -> deque[float]:
        return self.supervision.solver_failure_walls

    @property
    def consecutive_solver_failures(self) -> int:
        return self.memory.failures

    def fly(self, fleet: Fleet, *, shadow: bool) -> None:
        """Fly ``fleet`` from the next tick on (the live bridge, or a replay's), sending its
        setpoints unless ``shadow``. The plan flown so far is forgotten: it was for the other
        fleet."""
        self.fleet = fleet
        self.shadow = shadow
        self.memory.forget()

    def now(self) -> float:
        """Service time, simulated seconds."""
        return (self.clock() - self._start) * self.time_scale

    # ---- scheduling and supervision ------------------------------------------------------
    async def run(self) -> None:
        """Tick forever. An exception inside a tick never ends this loop (see ``tick``)."""
        # Restarted (by the runtime's supervisor) after an unexpected end: resume at the next
        # due tick instead of counting every tick since the start as skipped.
        period = self.wall_period
        k = max(0, math.ceil((self.clock() - self._start) / period))
        self.running = True
        try:
            while True:
                due = self._start + k * period
                delay = due - self.clock()
                if delay > 0:
                    await self.sleep(delay)
                wall = self.clock()
                behind = int((wall - due) // period)
                if behind >= 1:
                    self.metrics.skipped_ticks += behind
                    k += behind
                    due = self._start + k * period
                self.metrics.jitter_ms.add(max(0.0, wall - due) * 1e3)
                last = self.supervision.last_tick_wall
                if last is not None:
                    self.metrics.period_ms.add((wall - last) * 1e3)
                self.supervision.last_tick_wall = wall
                await self.tick()
                k += 1
        finally:
            self.running = False
            if self.models is not None:
                self.models.close()     # its fit thread lives as long as the loop runs

    async def tick(self) -> TickReport | None:
        """One supervised tick: ``step``, with any exception caught, counted and flown safe."""
        ticks_before = self.metrics.ticks
        try:
            report = await self.step()
        except Exception as exc:  # no exception ends the loop: count it, say so, fly safe
            if self.metrics.ticks == ticks_before:
                self.metrics.ticks += 1
            self._tick_failed(exc)
            return None
        self.supervision.last_good_tick_wall = self.clock()
        self.supervision.fallback_hold = None
        return report

    def _tick_failed(self, exc: Exception) -> None:
        text = describe_error(exc)
        self.metrics.loop_errors += 1
        self.metrics.last_error = text
        self.metrics.last_error_tick = self.metrics.ticks - 1
        self.supervision.error_walls.append(self.clock())
        held = self.hold_controlled()
        what = f"position hold for vehicle(s) {held}" if held else "nothing to hold"
        self._safe_event("loop_error", f"control tick {self.metrics.ticks - 1} failed ({text}); "
                         f"this tick flies the fallback: {what}", "error")

    def _safe_event(self, kind: str, message: str, level: str) -> None:
        try:
            self.on_event(kind, message, level, None)
        except Exception:  # a broken event sink must not take the fallback down with it
            self.metrics.loop_errors += 1

    def controlled(self) -> dict[int, str]:
        """Vehicles this loop is responsible for right now: sysid -> "send" | "hold"."""
        if self.shadow:
            return {}
        demand = self._last_demand
        out = dict.fromkeys(demand.hold, "hold")
        out.update(dict.fromkeys(demand.send, "send"))
        return out

    def hold_controlled(self) -> list[int]:
        """Position hold for every vehicle the loop controls, at where it was when the trouble
        started (latched until a tick completes again); returns the vehicles held.

        Used by a failed tick and by the watchdog. It touches nothing but the fleet's snapshot
        and send_position_hold, each guarded, so it works when the rest of the tick does not.
        """
        controlled = self.controlled()
        if not controlled:
            return []
        if self.supervision.fallback_hold is None:
            self.supervision.fallback_hold = {}
        latched = self.supervision.fallback_hold
        try:
            snap = self.fleet.snapshot()
        except Exception:
            snap = {}
        for sysid in controlled:
            if sysid in latched:
                continue
            target: object = self._last_demand.hold.get(sysid)
            if target is None:
                state = snap.get(sysid)
                target = getattr(state, "position", None) if state is not None else None
            pos = finite3(target) if target is not None else None
            if pos is not None:
                latched[sysid] = pos
        held = []
        for sysid in sorted(controlled):
            pos = latched.get(sysid)
            if pos is None:
                continue      # never reported a finite position: nothing safe to send
            try:
                self.fleet.send_position_hold(sysid, pos)
                held.append(sysid)
            except Exception:
                self.metrics.loop_errors += 1
        return held

    def recent_errors(self, window_s: float = RECENT_S) -> int:
        cutoff = self.clock() - window_s
        return sum(1 for w in self.supervision.error_walls if w >= cutoff)

    def recent_solver_failures(self, window_s: float = RECENT_S) -> int:
        cutoff = self.clock() - window_s
        return sum(1 for w in self.supervision.solver_failure_walls if w >= cutoff)

    # ---- preparing the solver ahead of flight -------------------------------------------
    def preparation_request(self, demand: ControlDemand) -> SolveRequest | None:
        """The solve a tick would send for ``demand`` with the fleet as it is now: same key
        (settings, vehicle set, offsets), so a solver built for it is the one the tick uses; no
        obstacles (the warm-up sizes for the worst case anyway) and no previous plan. None when
        the demand has nothing to solve (no plan, no usable vehicle of it)."""
        plan = demand.plan
        if plan is None:
            return None
        snap = self._snapshot()
        sysids = usable_vehicles(demand, snap.states)
        if not sysids:
            return None
        cfg = self.setups.config(self.mpc_config(), demand.v_max)
        request, _, _ = solve_request(self.setups.setup(cfg, plan, sysids), plan, demand.t_ref,
                                      snap.states_of(sysids), np.zeros((len(sysids), 3)), (),
                                      None)
        return request

    async def prepare(self, demands: Sequence[ControlDemand]) -> str | None:
        """Build and warm up the solver for each of ``demands`` (e.g. the take-off, then the
        flight's speed limits) before the ticks that fly them, so no tick pays a construction;
        the last one stays built. None when ready, else why not (the tick then builds)."""
        problems = []
        for demand in demands:
            req = self.preparation_request(demand)
            if req is None:
                problems.append("no usable vehicle of the plan to prepare for")
                continue
            why = await self.worker.prepare(req, self.deadline_s)
            if why is not None:
                problems.append(why)
        return "; ".join(problems) or None

    # ---- the tick ------------------------------------------------------------------------
    def _snapshot(self) -> Snapshot:
        return Snapshot(self.now(), time.monotonic(), self.time_scale, self.fleet.snapshot())

    def _collision(self, what: str) -> None:
        self.on_event("collision", what, "error", None)

    async def step(self) -> TickReport:
        """One control tick (also called directly by tests)."""
        snap = self._snapshot()
        demand = self.demand(snap.t, snap.states)
        self._last_demand = demand
        if not self.shadow:
            send_holds(self.fleet, demand, self.start_state, self.on_event)
        cfg = self.setups.config(self.mpc_config(), demand.v_max)
        selection = select(demand, snap, self.settings.stale_after_s)
        records = gather(self.obstacles, demand, snap, selection, cfg.avoidance_params)
        geometry = converted(records)
        report = TickReport(self.metrics.ticks, snap.t, snap.states, selection.sysids, {}, {},
                            None, None, records, None, [])
        plan = demand.plan
        if plan is None or not selection.sysids:
            return self._idle(report, demand, snap, scored(records, geometry))

        sysids = selection.sysids
        # Plan from where the vehicles will be when this tick's setpoints act (measured x0 stays
        # for the metrics); the reference and moving obstacles are taken at that time too.
        start = self.start_state.start(snap, sysids)
        # Grown by how far off its prediction the least certain vehicle may be (old fixes);
        # each pair's separation by both of its vehicles' (the solve's pair_grow).
        uncertainty = np.array([position_uncertainty_m(age + start.lead_s)
                                for age in start.fix_ages])
        grow = float(uncertainty.max()) if len(uncertainty) else 0.0
        if demand.uncertainty:
            uncertainty = uncertainty + np.array([demand.uncertainty.get(s, 0.0)
                                                  for s in sysids])
        seen = for_solve(records, geometry, snap.t, start.lead_s, start.x0_plan[:, :3],
                         cfg.avoidance_params, self.memory.cuts, grow_m=grow)
        self.memory.cuts = dict(seen.cuts)
        for note in seen.notes:
            self.on_event("fallback", note, "warning", None)
        self.memory.for_vehicles(sysids)
        self._adopt_late(sysids)
        setup = self.setups.setup(cfg, plan, sysids)
        request, ref_pos, ref_vel = solve_request(
            setup, plan, demand.t_ref + start.lead_s, start.x0_plan,
            self.memory.inputs_before(sysids), seen.visible, self.memory.plan, uncertainty)
        late, outcome = await self._solve(request, sysids)
        decision = decide_for(cfg, outcome.result if outcome else None, late=late,
                              error=outcome.error if outcome else None,
                              previous=self.memory.plan, previous_age=self.memory.age,
                              x0=start.x0_plan, obstacles=seen.visible, hold_s=self._hold_s())
        self._count(decision, late)
        self.memory.remember(decision, sysids)

        out = send_inputs(self.fleet, decision, sysids, demand, shadow=self.shadow, snap=snap,
                          start=start, models=self.models,
                          a_command_max=cfg.limits.a_max, on_event=self.on_event,
                          record=self._record)
        self.memory.u_prev.update(out.flown)
        if self.models is not None:
            self._observe_models(snap.t, snap.states, out.sent)

        positions = start.x0[:, :3]
        warnings = score_safety(self.metrics, sysids, positions, scored(records, geometry),
                                silent_positions(demand, snap.states, sysids), self._collision)
        self.metrics.formation_error_m = self.formation_error.update(
            setup, plan, demand.t_ref, ref_vel, start.fix_ages, positions)
        self.metrics.ticks += 1
        report = replace(report, inputs=out.inputs, plans=plans_of(decision, sysids),
                         ref_position=ref_pos[0].tolist(), ref_velocity=ref_vel[0].tolist(),
                         source=decision.source, warnings=warnings)
        self.on_tick(report)
        return report

    def _hold_s(self) -> float | None:
        """How long this tick's inputs are likely held (simulated s): the last tick period."""
        last = self.metrics.period_ms.last
        return None if last is None else last * 1e-3 * self.time_scale

    def _observe_models(self, t: float, states: Mapping[int, VehicleView],
                        sent: Mapping[int, Vec3]) -> None:
        """Feed the response models this tick (their fits run in their own thread) and say
        when a model's online check starts or stops inverting it."""
        assert self.models is not None
        for sysid, note in self.models.observe(t, states, sent):
            level = "warning" if "rejected" in note else "info"
            self.on_event("vehicle_model", f"vehicle {sysid}: {note}", level, sysid)

    def _record(self, sysid: int, u: np.ndarray) -> None:
        self.start_state.commands.record(sysid, self.now(), u)

    def _idle(self, report: TickReport, demand: ControlDemand, snap: Snapshot,
              scored_now: list[Obstacle]) -> TickReport:
        """A tick with nothing to solve: the plan is forgotten, the watched vehicles scored."""
        self.memory.forget()
        ids, positions = watched(demand, snap.states)
        if len(ids) >= 2:
            score_safety(self.metrics, ids, positions, scored_now, None, self._collision)
        if self.models is not None:
            self._observe_models(snap.t, snap.states, {})
        self.metrics.ticks += 1
        self.on_tick(report)
        return report

    def _adopt_late(self, sysids: tuple[int, ...]) -> None:
        late = self.worker.take_late()
        if self.memory.adopt_late(late, self.metrics.ticks, sysids) and late is not None:
            self.metrics.solve_ms.add(late.elapsed_s * 1e3)   # late ones count in the statistics

    async def _solve(self, request: SolveRequest, sysids: tuple[int, ...]
                     ) -> tuple[bool, SolveOutcome | None]:
        """This tick's solve within its deadline: (late, outcome)."""
        if self.worker.busy:
            # Last tick's solve is still running: wait for it within this tick's deadline and
            # fly its plan (one step old) rather than shift an older one further.
            if await self.worker.wait_pending(self.deadline_s):
                self._adopt_late(sysids)
            return True, None
        outcome = await self.worker.solve(request, self.deadline_s)
        if outcome is None:
            self.memory.late_tick = (self.metrics.ticks, sysids)
            return True, None
        self.metrics.solve_ms.add(outcome.elapsed_s * 1e3)
        return False, outcome

    def _count(self, decision: Decision, late: bool) -> None:
        """The decision in the metrics and the events."""
        change = self.overload.observe(late, self.metrics.solve_ms.summary,
                                       self.metrics.deadline_ms)
        self.metrics.overloaded = self.overload.overloaded
        if change is not None:
            self.on_event("controller_overloaded", change[1], change[0], None)
        if late:
            self.metrics.late_solves += 1
        if decision.failed:
            self.metrics.solver_failures += 1
            self.supervision.solver_failure_walls.append(self.clock())
            self.memory.failures += 1
            self.on_event("solver_failure", decision.failure, "warning", None)
        elif not late:
            self.memory.failures = 0
        if decision.source == "shifted":
            self.metrics.shifted += 1
        elif decision.source == "brake":
            self.metrics.brake += 1
        if decision.source != "solve":
            # While overloaded, a late tick is one of many the overload event already names.
            if not (late and self.overload.overloaded):
                self.on_event("fallback", f"{decision.source}: {decision.reason}", "warning",
                              None)
        elif decision.reason:  # distributed: some vehicles brake in their corridors
            self.on_event("fallback", f"agent braking: {decision.reason}", "warning", None)

