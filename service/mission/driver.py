"""The async side of the mission: drives the vehicles through the lifecycle of the machine.

Takeoff convention: ArduPilot vehicles take off with MAV_CMD_NAV_TAKEOFF in GUIDED (they ignore
setpoints until airborne) and join the controller once above 90 % of the formation altitude; PX4
vehicles climb in OFFBOARD under the controller, which flies a vertical reference from where the
fleet stands (the formation during the climb is the fleet's layout on the ground).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Coroutine, Mapping
from typing import Any

import numpy as np

from service.config import ServiceConfig
from service.control.loop import IDLE, ControlDemand
from service.mission.machine import MissionConflict, MissionMachine, MissionState, Transition
from service.mission.plan import (
    FlightPlan,
    ScenarioReferenceLoader,
    build_hold_plan,
    build_mission_plan,
    build_takeoff_plan,
)
from service.mission.spec import MissionSpec

S = MissionState
_CONTROLLED = (S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING, S.LANDING)
EventSink = Callable[[str, str, str, int | None], None]
ABORT_HOLD_S = 2.0       # hold before landing on abort, simulated s
STREAM_LEAD_S = 1.2      # setpoint stream before the OFFBOARD switch (PX4 wants > 1 s), simulated s
# Reference governor while flying: the reference point slows down when the fleet lags behind
# its formation slots (mean distance, m) and runs at full speed again once it has caught up.
GOVERNOR_FULL_M = 1.0    # at or below this formation error: full speed
GOVERNOR_SLOW_M = 2.5    # at or above: the slowest rate
GOVERNOR_MIN_RATE = 0.2  # never stopped outright, so a vehicle stuck behind an obstacle cannot
                         # hold the whole fleet forever


def governor_rate(formation_error_m: float | None) -> float:
    """Reference time advanced per unit of mission time, from the fleet's formation error.

    Without it, a fleet that had to brake (a failed solve) or detour finds its reference far
    ahead and chases it at the speed limit, where the avoidance constraints are hardest to meet.
    """
    if formation_error_m is None or formation_error_m <= GOVERNOR_FULL_M:
        return 1.0
    frac = (formation_error_m - GOVERNOR_FULL_M) / (GOVERNOR_SLOW_M - GOVERNOR_FULL_M)
    return float(max(GOVERNOR_MIN_RATE, 1.0 - (1.0 - GOVERNOR_MIN_RATE) * min(frac, 1.0)))


class MissionFailed(Exception):
    """A vehicle could not be prepared or flown (the mission goes to landing/aborted)."""


class MissionDriver:
    """Owns the state machine and the current flight plan; tells the control tick what to do."""

    def __init__(self, bridge: Any, config: ServiceConfig, load_reference: ScenarioReferenceLoader,
                 *, now: Callable[[], float], emit: EventSink,
                 formation_error: Callable[[], float | None],
                 expected_vehicles: int = 0) -> None:
        self.bridge = bridge
        self.config = config
        self.load_reference = load_reference
        self.now = now
        self.emit = emit
        self.formation_error = formation_error
        self.expected_vehicles = expected_vehicles
        self.machine = MissionMachine()
        self.spec: MissionSpec | None = None
        self.plan: FlightPlan | None = None          # current phase
        self.mission_plan: FlightPlan | None = None  # the mission proper (for progress/display)
        self.sysids: tuple[int, ...] = ()
        self._phase_start = 0.0
        self._paused_ref_t = 0.0
        self._started_at: float | None = None
        self._send: frozenset[int] = frozenset()
        self._hold: dict[int, tuple[float, float, float]] = {}
        self._task: asyncio.Task[None] | None = None
        self._wake = asyncio.Event()
        self.on_plan: Callable[[FlightPlan, float], None] = lambda plan, t0: None
        self.on_mission_plan: Callable[[FlightPlan, float], None] = lambda plan, t0: None
        self._pause_plan: FlightPlan | None = None
        self._governed_t: float | None = None         # mission time of the last governor step
        self.reference_delay_s = 0.0                  # reference held back so far (this phase)
        self.stalled_progress: float | None = None    # progress when a loop stall stopped it

    # ---- operator side -------------------------------------------------------------------
    @property
    def state(self) -> MissionState:
        return self.machine.state

    def set_mission(self, spec: MissionSpec) -> None:
        self.machine.command("set")
        self.spec = spec
        self.emit("mission_state", f"mission set: {spec.type}", "info", None)

    def command(self, name: str) -> Transition:
        tr = self.machine.command(name, has_mission=self.spec is not None)
        self._announce(tr)
        if name == "start":
            self._restart_task(self._run_start())
        elif name == "pause":
            self._paused_ref_t = self.now() - self._phase_start
            assert self.plan is not None
            point = self.plan.reference.sample(np.array([self._paused_ref_t]))[0][0]
            self._pause_plan = self.plan
            self._set_plan(build_hold_plan(self.plan, point), 0.0)
        elif name == "resume":
            assert self._pause_plan is not None
            self._set_plan(self._pause_plan, self.now() - self._paused_ref_t)
        elif name in ("abort", "land"):
            if tr.before == S.PREPARING:
                self._restart_task(self._run_disarm())
            elif tr.before != S.LANDING:
                self._restart_task(self._run_land(hold_first=name == "abort"))
        self._wake.set()
        return tr

    def hand_over(self, reason: str) -> Transition:
        """Stop flying the mission because the operator took the vehicles over (fleet hold or
        land sent to the autopilots): no more setpoints, the mission ends as aborted."""
        old = self._task
        if old is not None and not old.done():
            old.cancel()
        self._task = None
        tr = self.machine.event("handover", reason)
        self.plan = None
        self._announce(tr)
        self._wake.set()
        return tr

    def loop_stalled(self, reason: str) -> Transition | None:
        """The control loop stopped ticking (the watchdog holds the vehicles in place): the
        mission stops where it is and says so; it does not resume by itself when ticks come
        back (the operator starts again, lands or aborts). None when not flying."""
        if self.state not in (S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING):
            return None
        if self.stalled_progress is None:
            self.stalled_progress = self.progress()
        old = self._task
        if old is not None and not old.done():
            old.cancel()        # a take-off or flight sequence must not carry on underneath
        self._task = None
        if self.plan is not None:
            t = self._paused_ref_t if self.state == S.PAUSED else self.now() - self._phase_start
            point = self.plan.reference.sample(np.array([max(0.0, t)]))[0][0]
            self._set_plan(build_hold_plan(self.plan, point), self.now())
        tr = self.machine.event("stalled", reason)
        self._announce(tr)
        self._wake.set()
        return tr

    def progress(self) -> float:
        if self.stalled_progress is not None and self.state == S.HOLDING:
            return self.stalled_progress
        if self.state in (S.COMPLETED,) or (self.state == S.HOLDING and self.mission_plan):
            return 1.0
        if self.mission_plan is None or self.plan is None or self.state not in (S.FLYING, S.PAUSED):
            return 0.0
        t = self._paused_ref_t if self.state == S.PAUSED else self.now() - self._phase_start
        return float(np.clip(t / max(self.mission_plan.duration, 1e-6), 0.0, 1.0))

    def elapsed(self) -> float:
        return 0.0 if self._started_at is None else self.now() - self._started_at

    # ---- control tick side ---------------------------------------------------------------
    def demand(self, t: float, snapshot: Mapping[int, Any]) -> ControlDemand:
        if self.state == S.PREPARING:
            return ControlDemand(hold=dict(self._hold))
        if self.plan is None or self.state not in _CONTROLLED:
            return IDLE
        self._govern(t)
        return ControlDemand(plan=self.plan, t_ref=max(0.0, t - self._phase_start),
                             send=self._send)

    def _govern(self, t: float) -> None:
        """Hold the mission reference back (shift the phase start) while the fleet lags."""
        last, self._governed_t = self._governed_t, t
        if (self.state != S.FLYING or self.plan is not self.mission_plan or last is None
                or t <= last):
            return
        delay = (1.0 - governor_rate(self.formation_error())) * (t - last)
        if delay > 0.0:
            self._phase_start += delay
            self.reference_delay_s += delay

    # ---- internals -----------------------------------------------------------------------
    def _announce(self, tr: Transition) -> None:
        self.emit("mission_state", f"{tr.before.value} -> {tr.after.value}: {tr.message}",
                  "info", None)

    def _event(self, name: str, message: str = "") -> None:
        with contextlib.suppress(MissionConflict):   # an operator command got there first
            self._announce(self.machine.event(name, message))

    def _set_plan(self, plan: FlightPlan, phase_start: float) -> None:
        self.plan = plan
        self._phase_start = phase_start
        self._governed_t = None
        if plan is self.mission_plan and plan is not self._pause_plan:
            self.reference_delay_s = 0.0
        self.on_plan(plan, phase_start)

    def _restart_task(self, coro: Coroutine[Any, Any, None]) -> None:
        old = self._task
        if old is not None and not old.done():
            old.cancel()
        self._task = asyncio.create_task(self._guard(coro, old), name="mission")

    async def _guard(self, coro: Coroutine[Any, Any, None], old: asyncio.Task[None] | None) -> None:
        if old is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await old
        try:
            await coro
        except MissionFailed as exc:
            self.emit("command_failed", str(exc), "error", None)
            if self.state == S.LANDING:
                self._event("failed", str(exc))
            elif self.state in (S.PREPARING,):
                self._event("failed", str(exc))
                await self._run_disarm()
            else:
                self._event("failed", str(exc))
                await self._run_land(hold_first=True)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task

    async def _sleep_sim(self, seconds: float) -> None:
        await asyncio.sleep(seconds / self.config.time_scale)

    def _usable(self) -> dict[int, Any]:
        snap = self.bridge.snapshot()
        return {s: v for s, v in snap.items() if not v.lost and v.position is not None
                and v.velocity is not None}

    def _positions(self, sysids: tuple[int, ...]) -> np.ndarray:
        snap = self.bridge.snapshot()
        return np.array([snap[s].position for s in sysids], float)

    async def _wait_ready(self) -> tuple[int, ...]:
        deadline = self.now() + self.config.ready_timeout_s
        while True:
            usable = self._usable()
            enough = len(usable) >= max(1, self.expected_vehicles)
            if enough:
                return tuple(sorted(usable))
            if self.now() > deadline:
                raise MissionFailed(f"vehicles not ready after {self.config.ready_timeout_s} s: "
                                    f"{len(usable)} of {max(1, self.expected_vehicles)} report a "
                                    f"position")
            await self._sleep_sim(0.2)

    async def _run_start(self) -> None:
        self._started_at = self.now()
        self.stalled_progress = None
        self.mission_plan = None
        sysids = await self._wait_ready()
        self.sysids = sysids
        snap = self.bridge.snapshot()
        airborne = {s for s in sysids if -snap[s].position[2] > 0.5 * self.spec.altitude_m
                    and snap[s].armed}
        self._hold = {s: tuple(snap[s].position) for s in sysids}
        await self._sleep_sim(STREAM_LEAD_S)
        await self._switch_mode(sysids)
        await self._arm(sysids)
        self._event("ready", f"{len(sysids)} vehicles armed in offboard/guided")
        await self._take_off(sysids, airborne)
        self._event("airborne", "formation altitude reached")
        await self._fly()

    async def _switch_mode(self, sysids: tuple[int, ...]) -> None:
        pending = list(sysids)
        for _attempt in range(3):
            outcomes = await self.bridge.for_all("set_offboard", pending)
            pending = [s for s in pending if not _ok(outcomes.get(s))]
            if not pending:
                return
            await self._sleep_sim(0.5)
        raise MissionFailed("mode switch refused by vehicle(s) " + _details(outcomes, pending))

    async def _arm(self, sysids: tuple[int, ...]) -> None:
        deadline = self.now() + self.config.arm_timeout_s
        pending = [s for s in sysids if not self.bridge.snapshot()[s].armed]
        while pending:
            outcomes = await self.bridge.for_all("arm", pending)
            pending = [s for s in pending if not _ok(outcomes.get(s))]
            if not pending:
                return
            self.machine.message = "arming refused, retrying: " + _details(outcomes, pending)
            if self.now() > deadline:
                raise MissionFailed("arming refused: " + _details(outcomes, pending))
            await self._sleep_sim(1.0)

    async def _take_off(self, sysids: tuple[int, ...], airborne: set[int]) -> None:
        assert self.spec is not None
        alt = self.spec.altitude_m
        snap = self.bridge.snapshot()
        ardu = [s for s in sysids if snap[s].autopilot == "ardupilot" and s not in airborne]
        if ardu:
            outcomes = await self.bridge.for_all("takeoff", ardu, altitude_m=alt)
            bad = [s for s in ardu if not _ok(outcomes.get(s))]
            if bad:
                raise MissionFailed("takeoff refused: " + _details(outcomes, bad))
        self._hold = {}
        self._send = frozenset(s for s in sysids if s not in ardu)
        # Built now so the scenario's obstacles are shown where the mission will meet them.
        self.mission_plan = build_mission_plan(self.spec, sysids, self._positions(sysids),
                                               self.load_reference)
        self.on_mission_plan(self.mission_plan, self.now())
        plan = build_takeoff_plan(sysids, self._positions(sysids), alt, self.config.climb_speed)
        self._set_plan(plan, self.now())
        deadline = self.now() + self.config.takeoff_timeout_s
        while True:
            usable = self._usable()
            alts = {s: -usable[s].position[2] for s in sysids if s in usable}
            joined = {s for s in ardu if alts.get(s, 0.0) >= 0.9 * alt}
            self._send = frozenset(s for s in sysids if s not in ardu or s in joined)
            if alts and all(a >= 0.9 * alt for a in alts.values()):
                return
            if self.now() > deadline:
                raise MissionFailed(f"takeoff: formation altitude {alt} m not reached in "
                                    f"{self.config.takeoff_timeout_s} s")
            await self._sleep_sim(0.1)

    async def _fly(self) -> None:
        assert self.spec is not None
        usable = self._usable()
        sysids = tuple(s for s in self.sysids if s in usable)
        plan = build_mission_plan(self.spec, self.sysids, self._positions(sysids),
                                  self.load_reference)
        self.mission_plan = plan
        self._send = frozenset(self.sysids)
        self.on_mission_plan(plan, self.now())
        self._set_plan(plan, self.now())
        while True:
            await self._sleep_sim(0.1)
            if self.state == S.PAUSED:
                continue
            if self.state != S.FLYING:
                return
            if not self._usable().keys() & set(self.sysids):
                raise MissionFailed("every vehicle of the mission is lost")
            t = self.now() - self._phase_start
            if t < plan.duration:
                continue
            err = self.formation_error()
            settled = err is not None and err <= self.config.goal_tolerance_m
            if settled or t > plan.duration + self.config.settle_timeout_s:
                break
        why = "goal reached" if settled else f"reference ended; formation error {err} m"
        self._set_plan(build_hold_plan(plan, plan.goal), self.now())
        if self.spec.end == "land":
            self._event("reached_land", why)
            await self._run_land(hold_first=False)
        else:
            self._event("reached_hold", why)

    async def _run_land(self, hold_first: bool) -> None:
        if hold_first and self.plan is not None:
            point = self.plan.reference.sample(
                np.array([max(0.0, self.now() - self._phase_start)]))[0][0]
            self._set_plan(build_hold_plan(self.plan, point), self.now())
            self._send = frozenset(self.sysids)
            await self._sleep_sim(ABORT_HOLD_S)
        self.plan = None
        self._send = frozenset()
        sysids = tuple(s for s in self.sysids if s in self._usable())
        outcomes = await self.bridge.for_all("land", sysids)
        bad = [s for s in sysids if not _ok(outcomes.get(s))]
        if bad:
            self.emit("command_failed", "land refused: " + _details(outcomes, bad), "error", None)
        deadline = self.now() + self.config.takeoff_timeout_s
        while True:
            usable = self._usable()
            flying = [s for s in sysids if s in usable and usable[s].armed
                      and usable[s].landed_state != "on_ground"]
            if not flying:
                break
            if self.now() > deadline:
                raise MissionFailed(f"landing not confirmed by vehicle(s) {flying}")
            await self._sleep_sim(0.2)
        self._event("landed", "all vehicles on the ground")

    async def _run_disarm(self) -> None:
        self._hold = {}
        self.plan = None
        self._send = frozenset()
        if self.sysids:
            await self.bridge.for_all("disarm", self.sysids)


def _ok(outcome: Any) -> bool:
    return outcome is not None and not isinstance(outcome, BaseException) and bool(outcome.ok)


def _details(outcomes: Mapping[int, Any], sysids: list[int]) -> str:
    parts = []
    for s in sysids:
        o = outcomes.get(s)
        detail = str(o) if isinstance(o, BaseException) else (o.detail if o else "no answer")
        parts.append(f"vehicle {s}: {detail}")
    return "; ".join(parts)
