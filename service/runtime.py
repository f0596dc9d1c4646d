"""The service wired together: bridge, mission driver, control loop, events, recording, replay.

One asyncio loop runs all of it (and the API); the only other thread is the solver's. Every task
the runtime starts is tracked and cancelled/awaited in ``stop()``.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import sys
import time
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from service.broadcast import Broadcast
from service.config import ServiceConfig
from service.console import log_event
from service.control.identification import VehicleModels
from service.control.loop import LOST_COAST_S, ControlDemand, ControlLoop, TickReport
from service.control.obstacles import ObstacleStore
from service.control.settings import ControllerSettings
from service.control.solver import SolverFactory, SolverWorker, default_solver_factory
from service.control.watchdog import Watchdog
from service.errors import Conflict
from service.frames import obstacle_json
from service.mission.driver import MissionDriver
from service.mission.plan import FlightPlan
from service.mission.spec import MissionSpec, Waypoint
from service.mpc import MPCConfig
from service.recording import EventLog, SessionPaths, session_paths
from service.reference import Reference, WaypointReference
from service.tasks import cancel_and_wait

log = logging.getLogger(__name__)

PATH_EVERY_TICKS = 50
SWITCH_INTERVAL_S = 0.0005
THROTTLE_S = 0.5                  # per kind: at most one fallback/solver event per this (wall s)
THROTTLED = ("fallback", "solver_failure", "loop_error")
RESTART_S = 0.1                   # wall s before the control loop is restarted after it ended
HEALTH_WINDOW_S = 10.0            # wall s: errors / failures this recent make the service degraded


def _scenario_overrides(config: ServiceConfig) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if config.avoidance:
        out["avoidance"] = config.avoidance
    if config.formation:
        out["formation"] = config.formation
    return out


class Runtime:
    """Everything ``serve`` runs; the API talks to this object only."""

    def __init__(self, config: ServiceConfig, *,
                 solver_factory: SolverFactory = default_solver_factory,
                 bridge_factory: Callable[[Any], Any] | None = None,
                 expected_vehicles: int | None = None, links: tuple[str, ...] | None = None,
                 shadow: bool = False, record: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        # The control loop's (and so the mission's) time base, wall seconds. Real vehicles: the
        # monotonic clock. Simulated vehicles in this process (service.testing): their clock, so
        # a CPU-starved process slows both alike (see service.testing.simulated_wall_clock).
        self.clock = clock
        self.token = config.token or (secrets.token_urlsafe(24) if config.auth_required else None)
        self.scenario = None
        if config.scenario:
            from service.scenario import load_scenario

            self.scenario = load_scenario(config.scenario, **_scenario_overrides(config))
        mpc = self.scenario.mpc if self.scenario else MPCConfig()
        if not self.scenario and (config.avoidance or config.formation):
            mpc = replace(mpc, **_scenario_overrides(config))
        self.settings = ControllerSettings(mpc, config.tick_hz,
                                           delay_compensation=config.delay_compensation,
                                           state_estimation=config.state_estimation)
        self.obstacles = ObstacleStore()
        if self.scenario:
            self.obstacles.load_scenario(self.scenario.obstacles)
        self.hub = Broadcast()
        self.recent_events: deque[dict[str, Any]] = deque(maxlen=500)
        self.record = config.record if record is None else record
        self.paths: SessionPaths | None = session_paths(config.record_dir) if self.record else None
        self.event_log = EventLog(self.paths.events if self.paths else None)
        self.links = links if links is not None else config.links
        if expected_vehicles is None:
            expected_vehicles = len(config.vehicles) if config.vehicles else config.stub
        self.expected_vehicles = expected_vehicles
        self.signing_key = _signing_key(config)
        self.shadow = shadow
        self._bridge_factory = bridge_factory
        self._solver_factory = solver_factory
        self._tasks: set[asyncio.Task[Any]] = set()
        self._throttle: dict[str, float] = {}
        self._tick_count = 0
        self._path_sent_tick = -PATH_EVERY_TICKS
        self._path: list[list[float]] | None = None
        self._path_plan: FlightPlan | None = None
        self.last_frame: dict[str, Any] | None = None
        self.bridge: Any = None
        self.loop: ControlLoop | None = None
        self.mission: MissionDriver | None = None
        self.worker: SolverWorker | None = None
        # Each vehicle's response, identified in flight (shown in /api/fleet, used by the loop).
        self.vehicle_models = VehicleModels(1.0 / self.config.tick_hz,
                                            enabled=self.config.vehicle_model)
        self.watchdog: Watchdog | None = None
        self.loop_restarts = 0
        self.replay: Any = None          # service.replay.ReplayController while one is active
        self.started_unix = time.time()
        self._switch_interval: float | None = None

    def _loop_mpc_config(self) -> MPCConfig:
        """The controller settings the loop plans with: never a jerk above what an autopilot of
        the fleet flies (ArduCopter shapes its acceleration input with ~5 m/s³)."""
        cfg = self.settings.config
        bridge = self.bridge
        snap = bridge.snapshot() if bridge is not None else {}
        jerk = self.vehicle_models.planning_jerk(
            {s: getattr(st, "autopilot", "unknown") for s, st in snap.items()})
        if jerk is None or jerk >= cfg.limits.jerk_max:
            return cfg
        return replace(cfg, limits=replace(cfg.limits, jerk_max=jerk))

    # ---- lifecycle -----------------------------------------------------------------------
    async def start(self) -> None:
        from mavlink_bridge import Bridge, BridgeConfig

        # The solver thread and the loop share the GIL; with the default 5 ms switch interval a
        # solve that hands the GIL back and forth (numpy between C calls) waits ~5 ms per handoff
        # while the loop is busy, which turned 10 ms solves into 100+ ms ones under load.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        factory = self._bridge_factory or Bridge
        self.bridge = factory(BridgeConfig(
            links=tuple(self.links), origin=self.config.origin,
            heartbeat_timeout_s=self.config.heartbeat_timeout_s,
            tlog_path=self.paths.tlog if self.paths else None,
            vehicles=self.config.vehicles, signing_key=self.signing_key,
            time_scale=self.config.time_scale))
        await self.bridge.start()
        self.worker = SolverWorker(self._solver_factory)
        self.loop = ControlLoop(
            fleet=self.bridge, demand=self._demand, obstacles=self.obstacles,
            mpc_config=self._loop_mpc_config, worker=self.worker,
            models=self.vehicle_models,
            tick_hz=self.config.tick_hz, time_scale=self.config.time_scale,
            deadline_fraction=self.config.deadline_fraction, on_tick=self._on_tick,
            on_event=lambda kind, msg, level, vehicle: self.emit(kind, msg, level, vehicle),
            shadow=self.shadow, delay_compensation=lambda: self.settings.delay_compensation,
            state_estimation=lambda: self.settings.state_estimation,
            clock=self.clock)
        p = self.settings.config.avoidance_params
        self.loop.metrics.separation_limit_m = (self.config.safety_separation_m
                                                or 2.0 * p.r_drone)
        self.loop.metrics.clearance_limit_m = p.r_drone
        self.mission = MissionDriver(
            self.bridge, self.config, self._load_reference, now=self.loop.now, emit=self.emit,
            formation_error=lambda: self.loop.metrics.formation_error_m if self.loop else None,
            expected_vehicles=self.expected_vehicles, safety=self._safety)
        self.mission.on_mission_plan = self._on_mission_plan
        self.mission.on_plan = self._on_plan
        self.mission.prepare_controller = self.loop.prepare
        initial = self.initial_mission()
        if initial is not None:
            self.mission.spec = initial
        self.spawn(self._pump_bridge_events(self.bridge), "bridge-events")
        # Holds must reach PX4 before COM_OF_LOSS_T (1 s of vehicle time) runs out, and not
        # between two ticks that are merely a little late.
        hold_after = max(3.0 * self.loop.wall_period, 0.3 / self.config.time_scale)
        self.watchdog = Watchdog(self.loop, on_stall=self._loop_stalled,
                                 hold_after_s=hold_after, check_s=min(0.1, hold_after / 2),
                                 on_recover=lambda msg: self.emit("watchdog", msg, "info"),
                                 last_error=self._recent_loop_error, clock=self.clock,
                                 while_stalled=self._loop_still_stalled)
        self.obstacles.rebuild(self.loop.now())
        self.spawn(self.obstacles.maintain(self.loop.now), "obstacle-index")
        self.spawn(self._supervise_loop(self.loop), "control-loop")
        self.spawn(self.watchdog.run(), "watchdog")
        self.emit("service", f"service started (tick {self.config.tick_hz} Hz, time scale "
                  f"{self.config.time_scale})", "info", None)

    async def stop(self) -> None:
        try:
            if self.replay is not None:
                await self.replay.stop()
            if self.mission is not None:
                await self.mission.close()
        finally:
            await cancel_and_wait(list(self._tasks))
            self._tasks.clear()
            try:
                if self.bridge is not None:
                    await self.bridge.stop()
            finally:
                if self.worker is not None:
                    self.worker.close()
                self.event_log.close()
                if self._switch_interval is not None:
                    sys.setswitchinterval(self._switch_interval)
                    self._switch_interval = None

    async def __aenter__(self) -> Runtime:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            exc = task.exception()
            log.error("task %s failed: %r", task.get_name(), exc)
            self.emit("error", f"internal task {task.get_name()} failed: {exc!r}", "error", None)

    async def _supervise_loop(self, loop: ControlLoop) -> None:
        """Run the control loop; should it ever end (it catches what a tick raises, so only a
        bug in its scheduling could), say so and start it again."""
        while True:
            try:
                await loop.run()
                why = "returned"
            except Exception as exc:
                why = f"failed: {exc!r}"
                log.exception("control loop failed")
            self.loop_restarts += 1
            self.emit("error", f"control loop {why}; restarting it", "error")
            await asyncio.sleep(RESTART_S)

    def _recent_loop_error(self) -> str | None:
        """The loop's last error if it came after the last completed tick (failing, not stuck)."""
        loop = self.loop
        if loop is None or not loop.error_walls:
            return None
        good = loop.last_good_tick_wall
        return loop.metrics.last_error if good is None or loop.error_walls[-1] > good else None

    def _loop_stalled(self, reason: str, held: list[int]) -> None:
        self.emit("watchdog", f"{reason}: position hold sent to vehicle(s) {held}", "error")
        if self.mission is not None and self.replay is None:
            self.mission.loop_stalled(reason)

    def _loop_still_stalled(self, reason: str) -> None:
        # A mission that moved on meanwhile (a take-off begun by the start sequence) is stopped
        # too: it must not claim to fly while the watchdog holds the vehicles.
        from service.mission.machine import MissionState as S

        mission = self.mission
        if (mission is not None and self.replay is None
                and mission.state in (S.TAKING_OFF, S.FLYING, S.PAUSED)):
            mission.loop_stalled(reason)

    # ---- mission -------------------------------------------------------------------------
    def _safety(self) -> tuple[float, float]:
        """(r_drone, margin) of the controller settings now: the size of a vehicle we avoid."""
        p = self.settings.config.avoidance_params
        return float(p.r_drone), float(p.margin)

    def initial_mission(self) -> MissionSpec | None:
        sc = self.scenario
        if sc is None:
            return None
        p0 = sc.reference.sample(np.array([0.0]))[0][0]
        altitude = max(-float(p0[2]), 1.0) if p0[2] < -1.0 else self.config.altitude_m
        if sc.name in ("case1", "case2"):
            return MissionSpec(type=sc.name, altitude_m=altitude)
        ref = sc.reference
        if isinstance(ref, WaypointReference) and len(ref.waypoints) >= 2:
            wps = tuple(Waypoint(tuple(map(float, w)), float(s))
                        for w, s in zip(ref.waypoints[1:], ref.speeds, strict=True))
            return MissionSpec(type="waypoints", altitude_m=altitude,
                               waypoints=(Waypoint(tuple(map(float, ref.waypoints[0])),
                                                   float(ref.speeds[0])), *wps))
        return None

    def _load_reference(self, name: str) -> tuple[Reference, np.ndarray | None]:
        from service.scenario import load_scenario

        if self.scenario is not None and self.scenario.name == name:
            sc = self.scenario
        else:
            sc = load_scenario(name)
        return sc.reference, np.asarray(sc.formation.offsets, float)

    def _on_mission_plan(self, plan: FlightPlan, t0: float) -> None:
        spec = self.mission.spec if self.mission else None
        if self.scenario is not None and spec is not None and spec.type == self.scenario.name:
            self.obstacles.load_scenario(self.scenario.obstacles, t0, plan.obstacle_shift)
        self._record_plan(plan, t0, "mission")

    def _on_plan(self, plan: FlightPlan, t0: float) -> None:
        self._record_plan(plan, t0, "phase")

    def _record_plan(self, plan: FlightPlan, t0: float, what: str) -> None:
        dt = 1.0 / self.config.tick_hz
        t = np.arange(0.0, plan.duration + dt, dt)
        pos, vel = plan.reference.sample(t)
        self.event_log.write({
            "kind": "plan", "what": what, "t": t0, "time_scale": self.config.time_scale,
            "sysids": list(plan.sysids), "offsets": plan.offsets.round(4).tolist(),
            "dt": dt, "positions": pos.round(4).tolist(), "velocities": vel.round(4).tolist(),
        })

    def _demand(self, t: float, snapshot: Any) -> ControlDemand:
        if self.replay is not None:
            return self.replay.demand(t, snapshot)
        assert self.mission is not None
        return self.mission.demand(t, snapshot)

    # ---- events --------------------------------------------------------------------------
    def now(self) -> float:
        return self.loop.now() if self.loop is not None else 0.0

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: Any) -> None:
        event = {"type": "event", "t": round(self.now(), 3), "kind": kind, "vehicle": vehicle,
                 "message": message, "level": level}
        self.event_log.write({**event, **extra})
        if kind in THROTTLED:
            # Every one is in the log; the dashboard gets at most one per kind per THROTTLE_S.
            wall = time.monotonic()
            if wall - self._throttle.get(kind, -1e9) < THROTTLE_S:
                return
            self._throttle[kind] = wall
        log_event(kind, message, level)
        self.recent_events.append(event)
        self.hub.publish(event)

    async def _pump_bridge_events(self, bridge: Any) -> None:
        queue = bridge.subscribe()
        levels = {"link_lost": "warning", "command_failed": "error", "link_regained": "info",
                  "statustext": "info", "duplicate_sysid": "error",
                  "position_suspect": "warning", "position_trusted": "info"}
        while True:
            ev = await queue.get()
            if ev.kind == "packet_error":
                continue
            if bridge is not self.bridge and self.replay is None:
                return
            message = _describe(ev)
            level = levels.get(ev.kind, "info")
            if ev.kind == "statustext":
                sev = ev.data.get("severity")
                level = "warning" if isinstance(sev, int) and sev <= 4 else "info"
            self.emit(ev.kind, message, level, ev.sysid)
            if ev.kind == "link_lost" and ev.sysid is not None:
                self._vehicle_lost(ev.sysid)
            elif (ev.kind == "link_regained" and ev.sysid is not None
                  and self.obstacles.remove_lost_vehicle(ev.sysid)):
                self.emit("obstacle", f"vehicle {ev.sysid} is back: no longer an obstacle",
                          "info", ev.sysid)

    def _vehicle_lost(self, sysid: int) -> None:
        mission = self.mission
        if mission is None or sysid not in mission.sysids or not mission.plan:
            return
        state = self.bridge.snapshot().get(sysid)
        if state is None or state.position is None:
            return
        p = self.settings.config.avoidance_params
        radius = 2.0 * p.r_drone + p.margin
        velocity = state.velocity or (0.0, 0.0, 0.0)
        # Last seen when its last position arrived, not now: the link is declared lost only
        # after the heartbeat timeout.
        age = max(0.0, time.monotonic() - state.last_position_time) * self.config.time_scale
        rec = self.obstacles.add_lost_vehicle(sysid, state.position, velocity, radius,
                                              self.now() - age, LOST_COAST_S)
        assert rec.center is not None and rec.radius is not None
        self.emit("obstacle", f"vehicle {sysid} lost: now an obstacle of radius "
                  f"{rec.radius:.2f} m at ({rec.center[0]:.1f}, {rec.center[1]:.1f}), covering "
                  f"its last position and {LOST_COAST_S:g} s of coasting", "warning", sysid,
                  obstacle=obstacle_json(rec))

    # ---- frames --------------------------------------------------------------------------
    def _on_tick(self, report: TickReport) -> None:
        self._tick_count = report.tick
        frame = self.state_frame(report)
        self.last_frame = frame
        self.hub.publish(frame)
        if report.source is not None:
            self.event_log.write({"kind": "tick", "t": round(report.t, 3), "tick": report.tick,
                                  "source": report.source,
                                  "solve_ms": self.loop.metrics.solve_ms.last
                                  if self.loop else None,
                                  "inputs": {str(k): [round(x, 4) for x in v]
                                             for k, v in report.inputs.items()}})

    def state_frame(self, report: TickReport) -> dict[str, Any]:
        m = self.loop.metrics if self.loop else None
        plan = self.mission.plan if self.mission else None
        if self.replay is not None:
            plan = self.replay.plan
        reference = None
        if report.ref_position is not None:
            reference = {"position": report.ref_position, "velocity": report.ref_velocity}
            stale = report.tick - self._path_sent_tick >= PATH_EVERY_TICKS
            if plan is not self._path_plan or stale:
                self._path_plan = plan
                self._path_sent_tick = report.tick
                self._path = plan.path(120).round(3).tolist() if plan is not None else None
                reference["path"] = self._path
        vehicles = []
        for sysid in sorted(report.snapshot):
            st = report.snapshot[sysid]
            vehicles.append({
                "id": sysid, "position": list(st.position) if st.position else None,
                "velocity": list(st.velocity) if st.velocity else None, "armed": bool(st.armed),
                "mode": st.mode, "lost": bool(st.lost), "input": report.inputs.get(sysid)})
        mission_plan = self.mission.mission_plan if self.mission else None
        waypoints = mission_plan.waypoints.round(3).tolist() if mission_plan is not None else []
        ap = self.settings.config.avoidance_params
        return {
            "type": "state", "t": round(report.t, 3), "tick": report.tick, "vehicles": vehicles,
            "reference": reference, "waypoints": waypoints,
            "plans": {str(k): v for k, v in report.plans.items()},
            # Only what is near the fleet goes out every tick; the full list is GET
            # /api/obstacles, fetched again when obstacles_version changes.
            "obstacles": [obstacle_json(o) for o in report.obstacles],
            "obstacles_version": self.obstacles.version,
            "obstacles_total": len(self.obstacles),
            "sensing_range_m": ap.sensing_range,
            "mission": {"state": self.mission.state.value if self.mission else "idle",
                        "progress": self.mission.progress() if self.mission else 0.0},
            "metrics": {
                "solve_ms": m.solve_ms.last if m else None,
                "min_separation_m": m.min_separation_m if m else None,
                "min_clearance_m": m.min_clearance_m if m else None,
                "formation_error_m": m.formation_error_m if m else None,
                "deadline_ms": m.deadline_ms if m else None,
                "input_norms": {str(k): float(np.linalg.norm(v)) for k, v in report.inputs.items()},
                "source": report.source,
            },
            "warnings": report.warnings,
            "replay": self.replay.status() if self.replay is not None else None,
        }

    # ---- fleet, start checks, replay -----------------------------------------------------
    def fleet_source(self) -> Any:
        """The bridge whose vehicles are shown: the replay's while one runs."""
        return self.replay.bridge if self.replay is not None else self.bridge

    def check_ready_to_start(self) -> None:
        """Refuse (409) a start with no vehicles, or with vehicles not reporting a position."""
        snap = self.bridge.snapshot()
        live = {s: v for s, v in snap.items() if not v.lost and not getattr(v, "foreign", False)}
        if not live:
            raise Conflict("cannot start: no vehicle is connected")
        waiting = sorted(s for s, v in live.items() if v.position is None or v.velocity is None)
        if waiting:
            raise Conflict(f"cannot start: vehicle(s) {waiting} report no position yet")
        if len(live) < self.expected_vehicles:
            raise Conflict(f"cannot start: {len(live)} of {self.expected_vehicles} expected "
                           f"vehicles connected")

    async def start_replay(self, name: str, speed: float, shadow: bool) -> dict[str, Any]:
        from service.mission.machine import MissionState as S
        from service.recording import resolve
        from service.replay import ReplayController

        if self.replay is not None:
            raise Conflict(f"a replay of {self.replay.name} is already running: stop it first")
        if self.mission is not None and self.mission.state not in (S.IDLE, S.COMPLETED,
                                                                    S.ABORTED):
            raise Conflict(f"cannot replay while the mission is {self.mission.state.value}")
        path = resolve(self.config.record_dir, name)
        if self.paths is not None and path.resolve() == self.paths.tlog.resolve():
            raise Conflict("cannot replay the recording of the running session")
        await check_replayable(path)
        ctl = await ReplayController.open(path, speed, shadow)
        self.replay = ctl
        assert self.loop is not None
        self.loop.fleet = ctl.bridge
        self.loop.shadow = True
        self.spawn(self._pump_bridge_events(ctl.bridge), "replay-events")
        self.spawn(self._end_replay_at_end_of_file(ctl), "replay-end")
        self.emit("replay", f"replay of {name} started (speed {speed}, shadow {shadow})", "info")
        return ctl.status()

    async def _end_replay_at_end_of_file(self, ctl: Any) -> None:
        """A replay inside the service ends by itself once the whole file has been played."""
        player = ctl.bridge.replay
        if player is None:
            return
        await player.finished.wait()
        if self.replay is ctl:
            await self.stop_replay(f"replay of {ctl.name} finished: end of the recording")

    async def stop_replay(self, why: str | None = None) -> None:
        ctl = self.replay
        if ctl is None:
            raise Conflict("no replay is running")
        if not ctl.owns_bridge:
            raise Conflict("this service is a replay: stop the process instead")
        self.replay = None
        assert self.loop is not None
        self.loop.fleet = self.bridge
        self.loop.shadow = self.shadow
        await ctl.stop()
        self.emit("replay", why or f"replay of {ctl.name} stopped", "info")

    def metrics(self) -> dict[str, Any]:
        assert self.loop is not None
        out = self.loop.metrics.as_dict()
        if self.bridge is not None and hasattr(self.bridge, "stats"):
            out["mavlink"] = mavlink_integrity(self.bridge.stats())
        out["last_tick_age_s"] = self._last_tick_age()
        out["loop_restarts"] = self.loop_restarts
        out["watchdog_stalls"] = self.watchdog.stalls if self.watchdog else 0
        return out

    def _last_tick_age(self) -> float | None:
        loop = self.loop
        if loop is None or loop.last_good_tick_wall is None:
            return None
        return round(loop.clock() - loop.last_good_tick_wall, 3)

    def health(self) -> dict[str, Any]:
        """healthy / degraded / stopped, with the reasons (GET /api/health)."""
        loop, dog = self.loop, self.watchdog
        reasons: list[str] = []
        status = "healthy"
        age = self._last_tick_age()
        ticking = bool(loop is not None and loop.running and dog is not None
                       and not dog.stalled and age is not None and age <= dog.stall_s)
        if loop is None or not loop.running:
            status = "stopped"
            reasons.append("control loop is not running")
        elif dog is not None and dog.stalled:
            status = "stopped"
            reasons.append(dog.reason or "control loop stalled")
        elif age is None:
            status = "degraded"
            reasons.append("control loop has not completed a tick yet")
        elif dog is not None and age > dog.stall_s:
            status = "stopped"
            reasons.append(f"no tick completed for {age:.1f} s")
        errors = loop.recent_errors(HEALTH_WINDOW_S) if loop else 0
        failures = loop.recent_solver_failures(HEALTH_WINDOW_S) if loop else 0
        consecutive = loop.consecutive_solver_failures if loop else 0
        solver_failing = consecutive > 0
        if errors:
            reasons.append(f"{errors} control tick(s) failed in the last {HEALTH_WINDOW_S:g} s "
                           f"(last: {loop.metrics.last_error if loop else None})")
        if solver_failing:
            reasons.append(f"solver failing: {consecutive} failed solve(s) in a row")
        elif failures:
            reasons.append(f"{failures} failed solve(s) in the last {HEALTH_WINDOW_S:g} s")
        lost: list[int] = []
        suspect: list[int] = []
        if self.bridge is not None:
            for sysid, st in sorted(self.fleet_source().snapshot().items()):
                if getattr(st, "lost", False):
                    lost.append(sysid)
                if getattr(st, "suspect", False):
                    suspect.append(sysid)
        if lost:
            reasons.append(f"vehicle(s) {lost} lost")
        if suspect:
            reasons.append(f"vehicle(s) {suspect} suspect (implausible position)")
        if status == "healthy" and (errors or solver_failing or failures or lost or suspect):
            status = "degraded"
        m = loop.metrics if loop else None
        return {
            "status": status, "reasons": reasons,
            "loop": {"running": bool(loop and loop.running), "ticking": ticking,
                     "last_tick_age_s": age, "ticks": m.ticks if m else 0,
                     "loop_errors": m.loop_errors if m else 0,
                     "recent_errors": errors, "window_s": HEALTH_WINDOW_S,
                     "last_error": m.last_error if m else None,
                     "restarts": self.loop_restarts},
            "watchdog": {"stalled": bool(dog and dog.stalled),
                         "reason": dog.reason if dog else None,
                         "stall_after_s": dog.stall_s if dog else None,
                         "stalls": dog.stalls if dog else 0},
            "solver": {"failing": solver_failing, "consecutive_failures": consecutive,
                       "recent_failures": failures},
            "vehicles": {"lost": lost, "suspect": suspect},
            "mission": {"state": self.mission.state.value if self.mission else "idle",
                        "message": self.mission.machine.message if self.mission else None},
        }


def _describe(ev: Any) -> str:
    d = ev.data or {}
    who = f"vehicle {ev.sysid}" if ev.sysid is not None else "bridge"
    if ev.kind == "statustext":
        return f"{who}: {d.get('text', '')}"
    if ev.kind == "mode_changed":
        return f"{who} mode {d.get('old', '?')} -> {d.get('new', d.get('mode', '?'))}"
    if ev.kind == "armed_changed":
        return f"{who} {'armed' if d.get('armed') else 'disarmed'}"
    if ev.kind == "link_lost":
        return f"{who}: link lost (no heartbeat)"
    if ev.kind == "link_regained":
        return f"{who}: link regained"
    if ev.kind == "vehicle_found":
        return f"{who} found ({d.get('autopilot', 'unknown')}) on {d.get('link', '?')}"
    if ev.kind == "position_suspect":
        return (f"{who}: position fix not trusted ({d.get('detail', '')}); flying on its last "
                "trusted fix")
    if ev.kind == "position_trusted":
        return f"{who}: position fixes consistent again ({d.get('detail', '')})"
    if ev.kind == "command_failed":
        return f"{who}: {d.get('command', 'command')} failed: {d.get('detail', d)}"
    return f"{who}: {ev.kind} {d}" if d else f"{who}: {ev.kind}"


async def check_replayable(path: Path) -> None:
    """Refuse (422, naming why) a file that is empty or not a .tlog before opening a replay."""
    from mavlink_bridge import TlogError
    from mavlink_bridge.tlog import check_tlog
    from service.errors import InvalidField

    try:
        await asyncio.to_thread(check_tlog, path)
    except TlogError as exc:
        raise InvalidField("name", str(exc)) from None


def mavlink_integrity(stats: Any) -> dict[str, Any]:
    """What /api/metrics says about the MAVLink traffic that was refused, and why."""
    t = stats.total
    return {"frames_in": t.packets_in, "bad_crc": t.bad_crc, "parse_errors": t.parse_errors,
            "signature_rejected": {"total": t.signature_rejected,
                                   "unsigned": getattr(t, "unsigned", 0),
                                   "bad_signature": getattr(t, "bad_signature", 0)},
            "duplicate_sysid": t.duplicate_sysid, "drops": t.drops,
            "unadmitted_frames": getattr(stats, "unadmitted_frames", 0),
            "unadmitted_sources": len(getattr(stats, "sources", {}) or {}),
            "inconsistent_heartbeats": getattr(stats, "inconsistent_heartbeats", 0)}


def _signing_key(config: ServiceConfig) -> bytes | None:
    """The key of ``signing_key_file``, read once at start-up (errors name the config key)."""
    if config.signing_key_file is None:
        return None
    from mavlink_bridge.signing import SigningKeyError, read_signing_key
    from service.config import ServiceConfigError

    try:
        return read_signing_key(config.signing_key_file)
    except SigningKeyError as exc:
        raise ServiceConfigError("signing_key_file", str(config.signing_key_file),
                                 str(exc)) from None


def default_record_dir() -> Path:
    return Path("recordings")
