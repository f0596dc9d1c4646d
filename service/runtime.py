"""The service wired together: bridge, mission driver, control loop, events, recording, replay.

One asyncio loop runs all of it (and the API); the only other thread is the solver's. The parts
are small and owned here: the tasks (:class:`TaskSupervisor`), the events (:mod:`service.events`),
the operator's commands (:mod:`service.operations`), the replay slot (:mod:`service.playback`),
the lost-vehicle policy (:class:`LostVehicles`), the tick display (:mod:`service.display`) and
the status readings (:mod:`service.status`). The API sees it only as ``Runtime.station``, a
:class:`service.station.Station` (:mod:`service.facade`).
"""

from __future__ import annotations

import asyncio
import secrets
import sys
import time
from collections import deque
from collections.abc import Callable, Coroutine, Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from mavlink_bridge import Bridge, BridgeConfig, VehicleState
from mavlink_bridge.tasks import TaskSupervisor
from service import startup, status
from service.broadcast import Broadcast
from service.config import ServiceConfig
from service.control.identification import VehicleModels
from service.control.loop import (
    IDLE,
    LOST_COAST_S,
    ControlDemand,
    ControlLoop,
    LoopDeps,
    LoopHooks,
    LoopSettings,
    TickReport,
)
from service.control.obstacles import LostVehicles, ObstacleStore
from service.control.solver import SolverFactory, SolverWorker, default_solver_factory
from service.control.watchdog import Watchdog
from service.display import Display
from service.events import EventFeed, pump
from service.facade import RuntimeStation
from service.mission.driver import MissionDriver
from service.mission.initial import initial_mission
from service.mission.plan import FlightPlan
from service.mpc import MPCConfig
from service.operations import Operations
from service.playback import Playback
from service.recording import EventLog, SessionPaths, plan_record, session_paths
from service.reference import Reference
from service.station import Json

if TYPE_CHECKING:
    from service.replay import ReplayController
    from service.scenario import Scenario

SWITCH_INTERVAL_S = 0.0005
RESTART_S = 0.1                   # wall s before the control loop is restarted after it ended
BridgeFactory = Callable[[BridgeConfig], Bridge]


class Runtime:
    """Everything ``serve`` runs; the API talks to its ``station`` only."""

    def __init__(self, config: ServiceConfig, *, scenario: Scenario | None = None,
                 solver_factory: SolverFactory = default_solver_factory,
                 bridge_factory: BridgeFactory | None = None,
                 expected_vehicles: int | None = None, links: tuple[str, ...] | None = None,
                 shadow: bool = False, record: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        # The control loop's (and so the mission's) time base, wall seconds. Real vehicles: the
        # monotonic clock. Simulated vehicles in this process (service.testing): their clock, so
        # a CPU-starved process slows both alike (see service.testing.simulated_wall_clock).
        self.clock = clock
        self.token = config.token or (secrets.token_urlsafe(24) if config.auth_required else None)
        # Parsed at the edge (serve_cli.check_serve_config, startup.configured_scenario): the
        # runtime reads no scenario file of its own (missions by name: _load_reference).
        if config.scenario and scenario is None:
            raise ValueError(f"config.scenario {config.scenario!r} names a scenario: give the "
                             "Runtime it parsed (service.startup.configured_scenario)")
        self.scenario = scenario
        self.settings = startup.controller_settings(config, self.scenario)
        self.obstacles = ObstacleStore()
        if self.scenario:
            self.obstacles.load_scenario(self.scenario.obstacles)
        self.hub = Broadcast()
        self.record = config.record if record is None else record
        self.paths: SessionPaths | None = session_paths(config.record_dir) if self.record else None
        self.event_log = EventLog(self.paths.events if self.paths else None)
        self.events = EventFeed(self.event_log, self.hub, self.now)
        self.links = links if links is not None else config.links
        if expected_vehicles is None:
            expected_vehicles = len(config.vehicles) if config.vehicles else config.stub
        self.expected_vehicles = expected_vehicles
        self.signing_key = startup.signing_key(config)
        self.shadow = shadow
        self._bridge_factory: BridgeFactory = bridge_factory or Bridge
        self._solver_factory = solver_factory
        self._tasks = TaskSupervisor("runtime", on_failure=self._task_failed)
        # What /api/controller reports and switches (switch_controller).
        self.controller_kind, self.engine_kind = config.controller, config.engine
        # Each vehicle's response, identified in flight (shown in /api/fleet, used by the loop).
        self.vehicle_models = VehicleModels(1.0 / self.config.tick_hz,
                                            enabled=self.config.vehicle_model)
        self.lost = LostVehicles(self.obstacles, safety=self._safety, now=self.now,
                                 coast_s=LOST_COAST_S, time_scale=config.time_scale)
        self.playback = Playback(config.record_dir, self.paths.tlog if self.paths else None,
                                 self._tasks, emit=self.emit, busy=self._replay_refused,
                                 on_switch=self._switch_fleet, watch=self._watch)
        self.display: Display | None = None
        self.station = RuntimeStation(self)
        self.bridge: Bridge | None = None
        self.loop: ControlLoop | None = None
        self.mission: MissionDriver | None = None
        self.ops: Operations | None = None
        self.worker: SolverWorker | None = None
        self.watchdog: Watchdog | None = None
        self.loop_restarts = 0
        self.started_unix = time.time()
        self._switch_interval: float | None = None

    @property
    def recent_events(self) -> deque[Json]:
        return self.events.recent

    @property
    def last_frame(self) -> Json | None:
        return self.display.last_frame if self.display is not None else None

    @property
    def replay(self) -> ReplayController | None:
        """The replay playing now, or None."""
        return self.playback.active

    def _loop_mpc_config(self) -> MPCConfig:
        """The controller settings the loop plans with: never a jerk above what an autopilot of
        the fleet flies (ArduCopter shapes its acceleration input with ~5 m/s³)."""
        cfg = self.settings.config
        snap = self.bridge.snapshot() if self.bridge is not None else {}
        jerk = self.vehicle_models.planning_jerk({s: st.autopilot for s, st in snap.items()})
        if jerk is None or jerk >= cfg.limits.jerk_max:
            return cfg
        return replace(cfg, limits=replace(cfg.limits, jerk_max=jerk))

    # ---- lifecycle -----------------------------------------------------------------------
    async def start(self) -> None:
        # The solver thread and the loop share the GIL; with the default 5 ms switch interval a
        # solve that hands the GIL back and forth (numpy between C calls) waits ~5 ms per handoff
        # while the loop is busy, which turned 10 ms solves into 100+ ms ones under load.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        cfg = self.config
        bridge = self.bridge = self._bridge_factory(BridgeConfig(
            links=tuple(self.links), origin=cfg.origin, heartbeat_timeout_s=cfg.heartbeat_timeout_s,
            tlog_path=self.paths.tlog if self.paths else None, vehicles=cfg.vehicles,
            signing_key=self.signing_key, time_scale=cfg.time_scale))
        await bridge.start()
        self.worker = SolverWorker(self._solver_factory)
        loop = self.loop = ControlLoop(
            LoopDeps(fleet=bridge, demand=self._demand, obstacles=self.obstacles,
                     mpc_config=self._loop_mpc_config, worker=self.worker,
                     models=self.vehicle_models,
                     delay_compensation=lambda: self.settings.delay_compensation,
                     state_estimation=lambda: self.settings.state_estimation,
                     clock=self.clock),
            LoopSettings(tick_hz=cfg.tick_hz, time_scale=cfg.time_scale,
                         deadline_fraction=cfg.deadline_fraction, shadow=self.shadow),
            LoopHooks(on_tick=self._on_tick,
                      on_event=lambda kind, msg, level, vehicle: self.emit(kind, msg, level,
                                                                           vehicle)))
        p = self.settings.config.avoidance_params
        loop.metrics.separation_limit_m = cfg.safety_separation_m or 2.0 * p.r_drone
        loop.metrics.clearance_limit_m = p.r_drone
        mission = self.mission = MissionDriver(
            bridge, cfg, self._load_reference, now=loop.now, emit=self.emit,
            formation_error=lambda: loop.metrics.formation_error_m,
            expected_vehicles=self.expected_vehicles, safety=self._safety,
            slot_error=loop.formation_error.slot_error, overload=loop.overload.cause)
        mission.on_mission_plan = self._on_mission_plan
        mission.on_plan = lambda plan, t0: self._record_plan(plan, t0, "phase")
        mission.prepare_controller = loop.prepare
        mission.spec = initial_mission(self.scenario, cfg.altitude_m) or mission.spec
        self.display = Display(mission, self.playback, loop.metrics, self.obstacles,
                               self.settings, self.hub, self.event_log)
        ops = self.ops = Operations(bridge, mission, self.playback, self.vehicle_models,
                                    self.lost, altitude_m=cfg.altitude_m,
                                    expected_vehicles=self.expected_vehicles, emit=self.emit)
        self._watch(bridge)
        # Holds must reach PX4 before COM_OF_LOSS_T (1 s of vehicle time) runs out, and not
        # between two ticks that are merely a little late.
        hold_after = max(3.0 * loop.wall_period, 0.3 / cfg.time_scale)
        self.watchdog = Watchdog(loop, on_stall=ops.loop_stalled,
                                 hold_after_s=hold_after, check_s=min(0.1, hold_after / 2),
                                 on_recover=lambda msg: self.emit("watchdog", msg, "info"),
                                 last_error=lambda: status.recent_loop_error(loop),
                                 clock=self.clock, while_stalled=ops.loop_still_stalled)
        self.obstacles.rebuild(loop.now())
        self.spawn(self.obstacles.maintain(loop.now), "obstacle-index")
        self._tasks.supervise(loop.run, "control-loop", restart_s=RESTART_S,
                              on_end=self._loop_ended)
        self.spawn(self.watchdog.run(), "watchdog")
        self.emit("service", f"service started (tick {cfg.tick_hz} Hz, time scale "
                  f"{cfg.time_scale})", "info", None)

    async def stop(self) -> None:
        try:
            await self.playback.close()
            if self.mission is not None:
                await self.mission.close()
        finally:
            await self._tasks.close()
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
        return self._tasks.spawn(coro, name)

    def _task_failed(self, task: asyncio.Task[Any], exc: BaseException) -> None:
        self.emit("error", f"internal task {task.get_name()} failed: {exc!r}", "error", None)

    def _loop_ended(self, why: str) -> None:
        """The control loop catches what a tick raises, so only a bug in its scheduling could
        end it: say so (it is started again)."""
        self.loop_restarts += 1
        self.emit("error", f"control loop {why}; restarting it", "error")

    # ---- wiring --------------------------------------------------------------------------
    def _safety(self) -> tuple[float, float]:
        """(r_drone, margin) of the controller settings now: the size of a vehicle we avoid."""
        p = self.settings.config.avoidance_params
        return float(p.r_drone), float(p.margin)

    def _load_reference(self, name: str) -> tuple[Reference, np.ndarray | None]:
        from service.scenario import load_scenario

        sc = self.scenario if self.scenario is not None and self.scenario.name == name \
            else load_scenario(name)
        return sc.reference, np.asarray(sc.formation.offsets, float)

    def _on_mission_plan(self, plan: FlightPlan, t0: float) -> None:
        spec = self.mission.spec if self.mission else None
        if self.scenario is not None and spec is not None and spec.type == self.scenario.name:
            self.obstacles.load_scenario(self.scenario.obstacles, t0, plan.obstacle_shift)
        self._record_plan(plan, t0, "mission")

    def _record_plan(self, plan: FlightPlan, t0: float, what: str) -> None:
        self.event_log.write(plan_record(plan, t0, what, 1.0 / self.config.tick_hz,
                                         self.config.time_scale))

    def _demand(self, t: float, snapshot: Mapping[int, VehicleState]) -> ControlDemand:
        replayed = self.playback.demand(t, snapshot)
        if replayed is not None:
            return replayed
        return self.mission.demand(t, snapshot) if self.mission is not None else IDLE

    def _on_tick(self, report: TickReport) -> None:
        if self.display is not None:
            self.display.on_tick(report)

    def _switch_fleet(self, replay: Bridge | None) -> None:
        """The loop reads a replay's fleet (in shadow mode) while one plays, else the live one."""
        assert self.loop is not None
        if replay is not None:
            self.loop.fly(replay, shadow=True)
        else:
            assert self.bridge is not None
            self.loop.fly(self.bridge, shadow=self.shadow)

    def _ops(self) -> Operations:
        assert self.ops is not None, "the runtime is not started"
        return self.ops

    def _replay_refused(self) -> str | None:
        return self.ops.replay_refused() if self.ops is not None else None

    def _watch(self, bridge: Bridge) -> None:
        """Emit ``bridge``'s events: the live bridge's always, a replay's while it plays."""
        def wanted() -> bool:
            return bridge is self.bridge or self.playback.bridge is bridge

        self.spawn(pump(bridge, self.events, wanted=wanted, on_event=self._ops().bridge_event),
                   "bridge-events" if bridge is self.bridge else "replay-events")

    # ---- what the parts share ------------------------------------------------------------
    def now(self) -> float:
        return self.loop.now() if self.loop is not None else 0.0

    async def switch_controller(self, controller: str, engine: str) -> None:
        """Fly ``controller`` on ``engine`` from a coming tick: built off the control path, then
        swapped between two ticks (SolverWorker.switch); raises what the build raised."""
        from service.control.solver import solver_factory

        if controller == self.controller_kind == "centralized":
            self.engine_kind = engine     # the engine is for distributed only: nothing to build
            return
        factory = solver_factory(controller, engine, self.config.workers, self.config.ray_address)
        if self.worker is not None:
            await self.worker.switch(factory)
        self._solver_factory = factory
        self.controller_kind, self.engine_kind = controller, engine

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: object) -> None:
        self.events.emit(kind, message, level, vehicle, **extra)
