"""The control tick: snapshot -> reference -> sensed obstacles -> solve (deadline) -> setpoints.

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
from typing import Any, Protocol

import numpy as np

from service.control.decision import decide
from service.control.estimation import StateEstimator
from service.control.identification import VehicleModels
from service.control.metrics import LoopMetrics
from service.control.obstacles import (
    ObstacleRecord,
    ObstacleStore,
    inflated,
    lost_vehicle_record,
)
from service.control.prediction import (
    DOUBLE_INTEGRATOR,
    CommandLog,
    ResponseModel,
    VehicleDelay,
    position_uncertainty_m,
    predict_fleet,
)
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
    # Mission vehicles the controller flies now (None: every usable one of the plan); the
    # others of the plan are planned around, not with.
    controlled: frozenset[int] | None = None
    obstacles: tuple[ObstacleRecord, ...] = ()   # vehicles not under our control, moving
    watch: tuple[int, ...] = ()     # also scored for separation (foreign vehicles; all of the
                                    # mission while the autopilots land and nothing is solved)
    v_max: float | None = None      # a tighter speed limit for this phase (join, landing)


IDLE = ControlDemand()
STALE_AFTER_S = 0.5     # vehicle (simulated) s without a position update: planned around,
                        # not with (at --time-scale X that is 0.5 / X wall s)
LOST_COAST_S = 1.0      # a vehicle gone silent may coast on this long (simulated s)
MAX_DEAD_TIME_S = 0.3  # an identified autopilot dead time is trusted up to this (s)
# Autopilots whose reported velocity is estimated from the fixes instead: PX4's carries a
# correlated error. ArduCopter's is clean, and its jerk-limited, overshooting response is not
# the commanded acceleration the filter's model assumes, so its velocity is used as reported.
ESTIMATED_AUTOPILOTS = frozenset({"px4"})
SPEED_MARGIN = 0.002    # solver states are clipped to (1 - this) * v_max per axis
NEARBY_MARGIN_M = 10.0  # obstacles this far beyond sensing range are in the frames (display)
RECENT_S = 10.0         # wall s: the window of "recent" loop errors / solver failures (health)
ERROR_TEXT_MAX = 300    # characters of an exception message kept in last_error


def solve_key(cfg: MPCConfig, sysids: tuple[int, ...], offsets: np.ndarray) -> tuple[Any, ...]:
    """What the solver is built for: a tick whose key differs needs another solver."""
    return (cfg, sysids, np.asarray(offsets, float).tobytes())


class TickError(RuntimeError):
    """A tick computed something that must not be flown (e.g. a non-finite acceleration)."""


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


def _finite3(p: Any) -> tuple[float, float, float] | None:
    """``p`` as three finite floats, or None."""
    try:
        out = (float(p[0]), float(p[1]), float(p[2]))
    except (TypeError, ValueError, IndexError):
        return None
    return out if all(math.isfinite(v) for v in out) else None


def describe_error(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return text if len(text) <= ERROR_TEXT_MAX else text[:ERROR_TEXT_MAX] + "..."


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
                 sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
                 models: VehicleModels | None = None,
                 delay_compensation: Callable[[], bool] = lambda: True,
                 state_estimation: Callable[[], bool] = lambda: True) -> None:
        self.fleet = fleet
        # Each vehicle's identified response (None: send the planned accelerations as they are).
        self.models = models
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
        self.delay_compensation = delay_compensation
        # Velocity from how the fixes move (service.control.estimation), not as reported.
        self.state_estimation = state_estimation
        self.estimator = StateEstimator()
        self.commands = CommandLog()         # accelerations sent, by vehicle (service time)
        # Identified per-vehicle responses (gain, drag, dead time); absent: double integrator.
        self.response_models: dict[int, ResponseModel] = {}
        self.lead_s = 0.0                    # last tick's prediction lead (0 when off)
        # Supervision (wall clock, self.clock): what the health report and the watchdog read.
        self.last_good_tick_wall: float | None = None   # last tick that completed
        self.error_walls: deque[float] = deque(maxlen=1000)
        self.solver_failure_walls: deque[float] = deque(maxlen=1000)
        self.running = False
        self._last_demand: ControlDemand = IDLE
        self._fallback_hold: dict[int, Vec3] | None = None   # latched while ticks fail

    def now(self) -> float:
        """Service time, simulated seconds."""
        return (self.clock() - self._start) * self.time_scale

    async def run(self) -> None:
        """Tick forever. An exception inside a tick never ends this loop (see ``tick``)."""
        # Restarted (by the runtime's supervisor) after an unexpected end: resume at the next
        # due tick instead of counting every tick since the start as skipped.
        k = max(0, math.ceil((self.clock() - self._start) / self.wall_period))
        self.running = True
        try:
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
        self.last_good_tick_wall = self.clock()
        self._fallback_hold = None
        return report

    def _tick_failed(self, exc: Exception) -> None:
        wall = self.clock()
        text = describe_error(exc)
        self.metrics.loop_errors += 1
        self.metrics.last_error = text
        self.metrics.last_error_tick = self.metrics.ticks - 1
        self.error_walls.append(wall)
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
        if self._fallback_hold is None:
            self._fallback_hold = {}
        latched = self._fallback_hold
        try:
            snap = self.fleet.snapshot()
        except Exception:
            snap = {}
        for sysid in controlled:
            if sysid in latched:
                continue
            target = self._last_demand.hold.get(sysid)
            if target is None:
                state = snap.get(sysid)
                target = getattr(state, "position", None) if state is not None else None
            pos = _finite3(target) if target is not None else None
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
        return sum(1 for w in self.error_walls if w >= cutoff)

    def recent_solver_failures(self, window_s: float = RECENT_S) -> int:
        cutoff = self.clock() - window_s
        return sum(1 for w in self.solver_failure_walls if w >= cutoff)

    @property
    def consecutive_solver_failures(self) -> int:
        return self._failures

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

    def _fix_ages(self, snap: Mapping[int, Any], sysids: tuple[int, ...],
                  mono: float) -> list[float]:
        """Simulated seconds since each fix was sampled (its autopilot time stamp on the bridge
        clock; until the clock offset is known, at least the time since it arrived)."""
        ages = []
        for s in sysids:
            age = getattr(snap[s], "fix_age_s", None)
            if age is None:
                age = self._age(snap[s], mono) * self.time_scale
            ages.append(max(0.0, float(age)))
        return ages

    def _delays(self, snap: Mapping[int, Any], sysids: tuple[int, ...],
                mono: float) -> list[VehicleDelay]:
        """Each vehicle's fix age, uplink and response, for the estimate and the prediction."""
        delays = []
        for s, age in zip(sysids, self._fix_ages(snap, sysids, mono), strict=True):
            st = snap[s]
            uplink = getattr(st, "uplink_latency_s", None)
            if uplink is None:   # no TIMESYNC answers: assume a symmetric link
                uplink = getattr(st, "latency_s", None) or 0.0
            model = self.response_models.get(s) or self._identified_response(s, st, uplink)
            delays.append(VehicleDelay(age, max(0.0, uplink), model))
        return delays

    def _estimate(self, snap: Mapping[int, Any], sysids: tuple[int, ...], x0: np.ndarray,
                  t: float, delays: list[VehicleDelay]) -> np.ndarray:
        """The measured states with each velocity estimated from the fixes, the reported
        velocity and the accelerations commanded (service.control.estimation), at the fixes'
        sample times. Off: the fixes as they are."""
        if not self.state_estimation():
            return x0
        out = np.array(x0, dtype=float, copy=True)
        for i, (s, d) in enumerate(zip(sysids, delays, strict=True)):
            if getattr(snap[s], "autopilot", None) not in ESTIMATED_AUTOPILOTS:
                continue
            est = self.estimator.update(s, t - d.fix_age_s, x0[i, :3], x0[i, 3:],
                                        self.commands.commands(s), d.lead_s, d.model)
            if np.all(np.isfinite(est)):
                out[i] = est
            else:
                self.estimator.forget(s)
        return out

    def _predict(self, sysids: tuple[int, ...], x0: np.ndarray, t: float,
                 delays: list[VehicleDelay]) -> tuple[np.ndarray, float]:
        """Delay compensation: the measured states moved from their fixes' sample times to when
        this tick's setpoints take effect (service.control.prediction); returns them and that
        lead (s). Off, or nothing known about the delays: the fixes as they are, lead 0."""
        if not self.delay_compensation():
            self.lead_s = 0.0
            return x0, 0.0
        out, lead = predict_fleet(x0, t, delays, [self.commands.commands(s) for s in sysids])
        if not np.all(np.isfinite(out)):
            self.lead_s = 0.0
            return x0, 0.0
        self.lead_s = lead
        return out, lead

    def _identified_response(self, sysid: int, st: Any, uplink: float) -> ResponseModel:
        """The vehicle's response for the prediction, from its identified model: its dead time
        always; gain and drag only when the setpoint mapping does not already invert them.
        An identified dead time is measured through the link, so the link's own delays (which
        the prediction adds separately) are taken off it."""
        if self.models is None:
            return DOUBLE_INTEGRATOR
        ax = self.models.model(sysid, getattr(st, "autopilot", "unknown") or "unknown").axes[0]
        dead = ax.dead_time_s
        if ax.identified:
            dead -= (getattr(st, "latency_s", None) or 0.0) + uplink
        dead = min(max(0.0, dead), MAX_DEAD_TIME_S)
        # What the setpoint mapping leaves uninverted (all of it while the model is checked).
        gain, drag = self.models.uncompensated(
            sysid, getattr(st, "autopilot", "unknown") or "unknown")
        return ResponseModel(gain, drag, dead)

    def _observe_models(self, t: float, snap: Mapping[int, Any], sent: Mapping[int, Vec3],
                        ) -> None:
        """Feed the response models this tick (their fits run in their own thread) and say
        when a model's online check starts or stops inverting it."""
        assert self.models is not None
        for sysid, note in self.models.observe(t, snap, sent):
            level = "warning" if "rejected" in note else "info"
            self.on_event("vehicle_model", f"vehicle {sysid}: {note}", level, sysid)

    def _forget_plan(self) -> None:
        self._plan = None
        self._plan_age = 0
        self._plan_ids = ()
        self._failures = 0

    def _watch(self, demand: ControlDemand, snap: Mapping[int, Any],
               obstacles_now: list[ObstacleRecord]) -> None:
        """Separation of vehicles nobody solves for (the autopilots are landing them): still
        counted, so a landing onto another vehicle is a collision in the metrics."""
        ids = tuple(s for s in demand.watch if s in snap and snap[s].position is not None)
        if len(ids) < 2:
            return
        positions = np.array([snap[s].position for s in ids], float)
        scored = [rec.to_mpc() for rec in obstacles_now
                  if rec.source not in ("lost_vehicle", "vehicle")]
        self.metrics.update_safety(ids, positions, scored)
        for what in self.metrics.new_collisions:
            self.on_event("collision", what, "error", None)

    def _tick_config(self, demand: ControlDemand) -> MPCConfig:
        """The controller settings a tick flies ``demand`` with (its phase's speed limit)."""
        cfg = replace(self.mpc_config(), dt=self.dt)
        if demand.v_max is not None and demand.v_max < cfg.limits.v_max:
            cfg = replace(cfg, limits=replace(cfg.limits, v_max=demand.v_max))
        return cfg

    def preparation_request(self, demand: ControlDemand) -> SolveRequest | None:
        """The solve a tick would send for ``demand`` with the fleet as it is now: same key
        (settings, vehicle set, offsets), so a solver built for it is the one the tick uses; no
        obstacles (the warm-up sizes for the worst case anyway) and no previous plan. None when
        the demand has nothing to solve (no plan, no usable vehicle of it)."""
        plan = demand.plan
        if plan is None:
            return None
        snap = self.fleet.snapshot()
        sysids = tuple(s for s in plan.sysids if _vehicle_usable(snap.get(s))
                       and (demand.controlled is None or s in demand.controlled))
        if not sysids:
            return None
        cfg = self._tick_config(demand)
        x0 = np.array([[*snap[s].position, *snap[s].velocity] for s in sysids], float)
        ref_pos, ref_vel = reference_window(plan.reference, demand.t_ref, cfg.dt, cfg.horizon)
        offsets = plan.offsets_for(sysids)
        return SolveRequest(solve_key(cfg, sysids, offsets), cfg, FormationSpec(offsets=offsets),
                            clip_speed(x0, cfg.limits.v_max), np.zeros((len(sysids), 3)),
                            ref_pos, ref_vel, (), None)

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

    async def step(self) -> TickReport:
        """One control tick (also called directly by tests)."""
        t = self.now()
        snap = self.fleet.snapshot()
        demand = self.demand(t, snap)
        self._last_demand = demand
        if not self.shadow:
            for sysid, pos in demand.hold.items():
                hold = _finite3(pos)
                if hold is None:
                    raise TickError(f"non-finite hold position {pos} for vehicle {sysid}")
                try:
                    self.fleet.send_position_hold(sysid, hold)
                except Exception as exc:   # e.g. its local-frame offset is not known yet
                    self.on_event("fallback", f"vehicle {sysid}: no position hold sent: {exc}",
                                  "warning", sysid)
                self.commands.forget(sysid)
                self.estimator.forget(sysid)   # the autopilot flies it: not our commands
        plan = demand.plan
        mono = time.monotonic()
        cfg = self._tick_config(demand)
        candidates = [s for s in (plan.sysids if plan else ()) if _vehicle_usable(snap.get(s))
                      and (demand.controlled is None or s in demand.controlled)]
        sysids = tuple(s for s in candidates
                       if self._age(snap[s], mono) * self.time_scale <= self.stale_after_s)
        # What is near any vehicle (the spatial index: far obstacles cost nothing); the sensing
        # filter below narrows it to the solve's vehicles and range.
        fleet_xyz = [st.position for st in snap.values()
                     if st is not None and getattr(st, "position", None) is not None]
        obstacles_now = self.obstacles.near(
            t, np.array(fleet_xyz, float).reshape(-1, 3),
            cfg.avoidance_params.sensing_range + NEARBY_MARGIN_M)
        obstacles_now.extend(rec.at(t) for rec in demand.obstacles)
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
            self._watch(demand, snap, obstacles_now)
            if self.models is not None:
                self._observe_models(t, snap, {})
            self.metrics.ticks += 1
            self.on_tick(report)
            return report

        x0 = np.array([[*snap[s].position, *snap[s].velocity] for s in sysids], float)
        # Plan from where the vehicles will be when this tick's setpoints act (measured x0 stays
        # for the metrics); the reference and moving obstacles are taken at that time too.
        delays = self._delays(snap, sysids, mono)
        x0_est = self._estimate(snap, sysids, x0, t, delays)
        x0_plan, lead = self._predict(sysids, x0_est, t, delays)
        x0_solve = clip_speed(x0_plan, cfg.limits.v_max)
        u_prev = np.array([self._u_prev.get(s, np.zeros(3)) for s in sysids], float)
        ref_pos, ref_vel = reference_window(plan.reference, demand.t_ref + lead, cfg.dt,
                                            cfg.horizon)
        offsets = plan.offsets_for(sysids)
        formation = FormationSpec(offsets=offsets)
        # Grown by how far off its prediction the least certain vehicle may be (old fixes).
        grow = max((position_uncertainty_m(d.fix_age_s + lead) for d in delays), default=0.0)
        mpc_obstacles = [inflated((rec.at(t + lead) if lead else rec).to_mpc(), grow)
                         for rec in obstacles_now]
        visible_list = sensed(mpc_obstacles, x0_plan[:, :3], cfg.avoidance_params.sensing_range)
        cuts: dict[str, Any] = {}
        recovered, notes = recover_start(list(visible_list), x0_plan[:, :3],
                                         cfg.avoidance_params.r_drone,
                                         cfg.avoidance_params.margin, self._cuts, cuts)
        self._cuts = cuts
        for note in notes:
            self.on_event("fallback", note, "warning", None)
        visible = tuple(recovered)
        if sysids != self._plan_ids:
            self._forget_plan()   # a plan for another vehicle set cannot be shifted onto this one
        self._adopt_late_result(sysids)
        key = solve_key(cfg, sysids, offsets)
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
            self.solver_failure_walls.append(self.clock())
            self._failures += 1
            why = error or (result.status if result is not None else "no result")
            self.on_event("solver_failure", f"solve failed: {why}", "warning", None)
        elif not late:
            self._failures = 0
        decision = decide(result, late=late, error=error, previous=self._plan, x0=x0_plan,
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
        bad = [s for i, s in enumerate(sysids) if not np.all(np.isfinite(decision.inputs[i]))]
        if bad:
            # Checked before anything goes out: no vehicle gets a partial tick.
            raise TickError(f"non-finite acceleration computed for vehicle(s) {bad} "
                            f"(source {decision.source})")
        sent: dict[int, Vec3] = {}
        for i, s in enumerate(sysids):
            u = decision.inputs[i]
            inputs[s] = [float(v) for v in u]
            if s in demand.send or self.shadow:
                self._u_prev[s] = u
                if not self.shadow:
                    a = (float(u[0]), float(u[1]), float(u[2]))
                    if self.models is not None:
                        # The estimated velocity: the drag term of the mapping would
                        # pass the reported velocity's error on as acceleration.
                        a = self.models.command(s, a, tuple(x0_est[i, 3:]), snap[s].autopilot,
                                                cfg.limits.a_max)
                    try:
                        self.fleet.send_acceleration(s, a)
                    except Exception as exc:   # the vehicle vanished from the bridge
                        self.on_event("fallback", f"vehicle {s}: no setpoint sent: {exc}",
                                      "warning", s)
                        continue
                    sent[s] = a
                self.commands.record(s, self.now(), u)
        if self.models is not None:
            self._observe_models(t, snap, sent)
        plans: dict[int, list[list[float]]] = {}
        if decision.plan is not None:
            xs = np.asarray(decision.plan.x)
            for i, s in enumerate(sysids):
                plans[s] = xs[:, i, :3].round(3).tolist()

        positions = x0[:, :3]
        silent = {s: tuple(snap[s].position) for s in (*plan.sysids, *demand.watch)
                  if s not in sysids and s in snap and snap[s].position is not None}
        scored = [rec.to_mpc() for rec in obstacles_now
                  if rec.source not in ("lost_vehicle", "vehicle")]
        warnings = self.metrics.update_safety(sysids, positions, scored, silent)
        for what in self.metrics.new_collisions:
            self.on_event("collision", what, "error", None)
        # Mirror the core's heading hold (Eq. 3 is undefined at rest / climbing vertically).
        if key != self._hold_key:
            self._hold_rot, self._hold_key = None, key
        rots = rotations_along(ref_vel, self._hold_rot)
        # Formation error of what was measured, against the reference when it was measured: the
        # fixes are a link delay old, the planning window starts a lead ahead of now.
        ages = self._fix_ages(snap, sysids, mono)
        ref_fix_pos, ref_fix_vel = reference_window(
            plan.reference, demand.t_ref - float(np.mean(ages)), cfg.dt, 0)
        desired = desired_states(formation, ref_fix_pos, ref_fix_vel, self._hold_rot)[0, :, :3]
        self._hold_rot = rots[min(1, len(rots) - 1)]
        self.metrics.formation_error_m = float(np.linalg.norm(positions - desired, axis=1).mean())
        self.metrics.ticks += 1
        report = replace(report, inputs=inputs, plans=plans, ref_position=ref_pos[0].tolist(),
                         ref_velocity=ref_vel[0].tolist(), source=decision.source,
                         warnings=warnings)
        self.on_tick(report)
        return report
