"""The async side of the mission: drives the vehicles through the lifecycle of the machine.

Preparing waits until every vehicle has what the control loop needs (a position, a velocity and
the offset of its local frame, which ArduCopter has only once its EKF has an origin) and says
what it waits for; a vehicle that cannot be prepared (mode or arming refused, never ready) is
left out with an event as long as enough remain.

Takeoff convention: ArduPilot vehicles take off with MAV_CMD_NAV_TAKEOFF in GUIDED (they ignore
setpoints until airborne) and join the controller once above 90 % of the formation altitude; PX4
vehicles climb in OFFBOARD under the controller, which flies a vertical reference from where the
fleet stands (the formation during the climb is the fleet's layout on the ground).

Then the fleet *joins* the formation in stages along synchronised straight lines
(:mod:`service.mission.join`) at ``join_speed``, flies the mission, and lands formation-aware:
spread to ground slots (nobody above anybody), descend together under the controller, and hand
over to the autopilots' LAND near the ground; separation is scored until they are down.
While flying, :class:`~service.mission.supervision.Supervisor` keeps track of which vehicles are
still ours; the others are moving obstacles and are re-engaged when back (policy ``reengage``).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable, Coroutine, Mapping, Sequence
from typing import Any

import numpy as np

from mavlink_bridge.clock import MONOTONIC, Clock
from mavlink_bridge.tasks import cancel_and_wait
from service.config import ServiceConfig
from service.control.demand import ControlDemand, FlightPlan
from service.mission import pacing
from service.mission.machine import (
    ACTIVE,
    MissionConflict,
    MissionMachine,
    MissionState,
    Transition,
)
from service.mission.moves import FormationMoves, MissionFailed, _details, _ok
from service.mission.pacing import GOVERNOR_FULL_M, governor_rate
from service.mission.plan import (
    ScenarioReferenceLoader,
    build_hold_plan,
    build_mission_plan,
    build_takeoff_plan,
)
from service.mission.spec import MissionSpec
from service.mission.supervision import Supervisor, frame_known, usable, waiting_for

S = MissionState
_CONTROLLED = (S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING, S.LANDING)
EventSink = Callable[[str, str, str, int | None], None]
STREAM_LEAD_S = 1.2      # setpoint stream before the OFFBOARD switch (PX4 wants > 1 s), simulated s
REENGAGE_RETRY_S = 3.0   # a refused re-engagement is tried again after this (simulated s)
TICK_STALL_S = 1.0       # no tick for this long (simulated s): the mission says so
REJOIN_S = 20.0          # a re-engaged vehicle flies at join speed this long at most
REJOINED_M = 0.5         # ... or until it is this close to its slot
# A vehicle re-joining is planned as this much less certain of its position (m): its state
# estimate and response model restart after the gap and it crosses the formation at join speed,
# where the honest PX4 response's tracking error ate the planning margin (0.75-0.80 m kept of
# 0.8; with this 0.96-1.06 m). Its pairs keep 2 r_drone + margin + this (service.mpc.separation).
REJOIN_UNCERTAINTY_M = 0.3
DEFAULT_SAFETY = (0.3, 0.2)   # r_drone, margin when no controller settings are given


class MissionDriver(FormationMoves):
    """Owns the state machine and the current flight plan; tells the control tick what to do."""

    def __init__(self, bridge: Any, config: ServiceConfig, load_reference: ScenarioReferenceLoader,
                 *, now: Callable[[], float], emit: EventSink,
                 formation_error: Callable[[], float | None],
                 expected_vehicles: int = 0,
                 safety: Callable[[], tuple[float, float]] = lambda: DEFAULT_SAFETY,
                 clock: Clock = MONOTONIC,
                 slot_error: Callable[[int], float | None] | None = None,
                 overload: Callable[[], str | None] = lambda: None) -> None:
        self.bridge = bridge
        self.clock = clock                            # what the mission's waits sleep on
        self.config = config
        self.load_reference = load_reference
        self.now = now
        self.emit = emit
        self.formation_error = formation_error
        self.slot_error = slot_error                  # one vehicle's distance from its slot
        self.overload = overload                      # why the controller lags, or None
        self.expected_vehicles = expected_vehicles
        self.safety = safety                          # (r_drone, margin), live
        self.machine = MissionMachine()
        self.supervisor = Supervisor(emit)
        self.spec: MissionSpec | None = None
        self.plan: FlightPlan | None = None          # current phase
        self.mission_plan: FlightPlan | None = None  # the mission proper (for progress/display)
        self.sysids: tuple[int, ...] = ()
        self._phase_start = 0.0
        self._paused_ref_t = 0.0
        # What the control tick last flew: the reference time and when. Progress and the end of
        # the reference follow these, not the clock: a loop that stops ticking stops them too.
        self._flown_ref_t = 0.0
        self._last_tick_t: float | None = None
        self._started_at: float | None = None
        self._send: frozenset[int] = frozenset()
        self._hold: dict[int, tuple[float, float, float]] = {}
        self._task: asyncio.Task[None] | None = None
        self._supervise_task: asyncio.Task[None] | None = None
        self._wake = asyncio.Event()
        self.on_plan: Callable[[FlightPlan, float], None] = lambda plan, t0: None
        self.on_mission_plan: Callable[[FlightPlan, float], None] = lambda plan, t0: None
        # Builds the controller for demands ahead of the ticks that fly them (the control
        # loop's ``prepare``): None when ready, else why not.
        self.prepare_controller: (Callable[[Sequence[ControlDemand]], Awaitable[str | None]]
                                  | None) = None
        self._pause_plan: FlightPlan | None = None
        self._governed_t: float | None = None         # mission time of the last governor step
        self.reference_delay_s = 0.0                  # reference held back so far (this phase)
        self._v_max: float | None = None              # phase speed limit (join, landing)
        self._joining = False
        self._watch_all = False                       # autopilots landing: score everyone
        self._ground_z: dict[int, float] = {}         # fleet-NED z of each vehicle's ground
        self._reengage_hold: dict[int, tuple[float, float, float]] = {}
        self._rejoining: dict[int, float] = {}       # re-engaged vehicle -> re-join deadline
        self._flown: frozenset[int] = frozenset()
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
            self.set_plan(build_hold_plan(self.plan, point), 0.0)
        elif name == "resume":
            assert self._pause_plan is not None
            self.set_plan(self._pause_plan, self.now() - self._paused_ref_t)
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
        self.supervisor.release_all()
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
            self.set_plan(build_hold_plan(self.plan, point), self.now())
        tr = self.machine.event("stalled", reason)
        self._announce(tr)
        self._wake.set()
        return tr

    def progress(self) -> float:
        if self.stalled_progress is not None and self.state == S.HOLDING:
            return self.stalled_progress
        if self.state in (S.COMPLETED,) or (self.state == S.HOLDING and self.mission_plan):
            return 1.0
        if (self.mission_plan is None or self.plan is None or self._joining
                or self.state not in (S.FLYING, S.PAUSED)):
            return 0.0
        t = self._paused_ref_t if self.state == S.PAUSED else self._flown_ref_t
        return float(np.clip(t / max(self.mission_plan.duration, 1e-6), 0.0, 1.0))

    def elapsed(self) -> float:
        return 0.0 if self._started_at is None else self.now() - self._started_at

    @property
    def reengage(self) -> bool:
        if self.spec is not None and self.spec.reengage is not None:
            return self.spec.reengage
        return self.config.reengage

    # ---- control tick side ---------------------------------------------------------------
    def demand(self, t: float, snapshot: Mapping[int, Any]) -> ControlDemand:
        flown = self.supervisor.update(snapshot, t) if self.state in ACTIVE else frozenset()
        self._flown = flown
        hold = {**self._hold, **self._reengage_hold}
        if self.state == S.PREPARING:
            return ControlDemand(hold=hold)
        if self.state not in _CONTROLLED:
            return ControlDemand()
        r_drone, margin = self.safety()
        obstacles = self.supervisor.obstacles(snapshot, flown, 2.0 * r_drone + margin, t,
                                              self.config.time_scale)
        others = tuple(s for s in snapshot if s not in flown)
        if self.plan is None:
            watch = tuple(snapshot) if self._watch_all else ()
            return ControlDemand(hold=hold, watch=watch)
        self._govern(t)
        v_max = self._v_max
        for sysid, until in list(self._rejoining.items()):
            if t > until or self._rejoined(sysid):
                del self._rejoining[sysid]
        if self._rejoining:
            v_max = self.config.join_speed if v_max is None else min(v_max,
                                                                     self.config.join_speed)
        t_ref = max(0.0, t - self._phase_start)
        self._flown_ref_t, self._last_tick_t = t_ref, t
        return ControlDemand(plan=self.plan, t_ref=t_ref,
                             send=self._send & flown, hold=hold, controlled=flown,
                             obstacles=obstacles, watch=others, v_max=v_max,
                             uncertainty=dict.fromkeys(self._rejoining, REJOIN_UNCERTAINTY_M))

    def _rejoined(self, sysid: int) -> bool:
        """Back in its slot: the vehicle's own slot error when the loop reports one (the
        fleet's mean hid a vehicle still metres off: the speed limit ended while it crossed
        the formation), else (no per-vehicle errors wired) the formation's."""
        if self.slot_error is not None:
            own = self.slot_error(sysid)     # None: not in the last solve yet
            return own is not None and own <= REJOINED_M
        err = self.formation_error()
        return err is not None and err <= GOVERNOR_FULL_M

    def _govern(self, t: float) -> None:
        """Hold the mission reference back (shift the phase start) while the fleet lags, and
        stop it while no vehicle is under our control: the mission must not report progress
        that nobody flies."""
        last, self._governed_t = self._governed_t, t
        if (self.state != S.FLYING or self.plan is not self.mission_plan or last is None
                or t <= last):
            return
        rate = governor_rate(self.formation_error()) if self._flown else 0.0
        delay = (1.0 - rate) * (t - last)
        if delay > 0.0:
            self._phase_start += delay
            self.reference_delay_s += delay

    def set_plan(self, plan: FlightPlan, phase_start: float) -> None:
        """Fly ``plan`` from now on, its reference time 0 at ``phase_start`` (the driver's
        clock): the phase's sequences call it, and a test or tool that puts the driver in a
        phase directly."""
        self.plan = plan
        self._phase_start = phase_start
        self._governed_t = None
        self._flown_ref_t = max(0.0, self.now() - phase_start)
        if plan is self.mission_plan and plan is not self._pause_plan:
            self.reference_delay_s = 0.0
        self.on_plan(plan, phase_start)

    # ---- internals -----------------------------------------------------------------------
    def _announce(self, tr: Transition) -> None:
        self.emit("mission_state", f"{tr.before.value} -> {tr.after.value}: {tr.message}",
                  "info", None)

    def _event(self, name: str, message: str = "") -> None:
        with contextlib.suppress(MissionConflict):   # an operator command got there first
            self._announce(self.machine.event(name, message))

    def _say(self, message: str, level: str = "info") -> None:
        """The mission's state detail; an event when it changes."""
        if message != self.machine.message:
            self.machine.message = message
            self.emit("mission_state", message, level, None)

    def _restart_task(self, coro: Coroutine[Any, Any, None]) -> None:
        old = self._task
        if old is not None and not old.done():
            old.cancel()
        self._task = asyncio.create_task(self._guard(coro, old), name="mission")

    async def _guard(self, coro: Coroutine[Any, Any, None], old: asyncio.Task[None] | None) -> None:
        if old is not None:
            # Let the cancelled sequence wind down first. asyncio.wait, not a suppressed await:
            # that also swallowed a cancel of this task (close() meanwhile), which then flew
            # the new sequence to its end while close() waited for it.
            try:
                await asyncio.wait([old])
            except asyncio.CancelledError:
                coro.close()         # never started: nothing to unwind
                raise
            if not old.cancelled():
                old.exception()      # retrieved: it ended before its cancel took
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
        await cancel_and_wait((self._task, self._supervise_task))

    async def _sleep_sim(self, seconds: float) -> None:
        await self.clock.sleep(seconds / self.config.time_scale)

    def _usable(self) -> dict[int, Any]:
        # A foreign vehicle (not in the pinned fleet, --vehicles) is never flown.
        return {s: v for s, v in self.bridge.snapshot().items()
                if usable(v) and not getattr(v, "foreign", False)}

    def _positions(self, sysids: tuple[int, ...]) -> np.ndarray:
        snap = self.bridge.snapshot()
        return np.array([snap[s].position for s in sysids], float)

    def _fewest(self, candidates: int) -> int:
        return max(1, min(self.config.min_vehicles, candidates))

    def _drop(self, sysids: tuple[int, ...], bad: Mapping[int, str], of: int) -> tuple[int, ...]:
        """Leave the vehicles in ``bad`` out of the mission, unless too few would be left."""
        keep = tuple(s for s in sysids if s not in bad)
        if len(keep) < self._fewest(of):
            raise MissionFailed("; ".join(f"vehicle {s}: {why}" for s, why in bad.items())
                                + f" (only {len(keep)} vehicle(s) left, at least "
                                f"{self._fewest(of)} needed)")
        for s, why in bad.items():
            self.supervisor.exclude(s, why)
            self._hold.pop(s, None)
        self.sysids = keep
        return keep

    async def _wait_ready(self) -> tuple[int, ...]:
        """Vehicles with everything the loop needs; says what it waits for meanwhile."""
        deadline = self.now() + self.config.ready_timeout_s
        want = max(1, self.expected_vehicles)
        while True:
            snap = self.bridge.snapshot()
            # A foreign vehicle (not in the pinned fleet, --vehicles) is never flown.
            heard = {s: v for s, v in snap.items()
                     if not v.lost and not getattr(v, "foreign", False)}
            missing = {s: w for s, v in heard.items() if (w := waiting_for(v)) is not None}
            ready = sorted(s for s in heard if s not in missing)
            if len(ready) >= want and not missing:
                return tuple(ready)
            if self.now() > deadline:
                if len(ready) >= self._fewest(len(heard)) and len(ready) >= 1:
                    for s, why in missing.items():
                        self.supervisor.exclude(s, f"not ready after "
                                                f"{self.config.ready_timeout_s:g} s: {why}")
                    return tuple(ready)
                raise MissionFailed(f"vehicles not ready after {self.config.ready_timeout_s} s: "
                                    f"{len(ready)} of {want} have what the controller needs"
                                    + "".join(f"; vehicle {s}: {w}" for s, w in missing.items()))
            if missing:
                s, w = min(missing.items())
                self._say(f"waiting for vehicle {s}: {w}")
            else:
                self._say(f"waiting for vehicles: {len(ready)} of {want} connected")
            await self._sleep_sim(pacing.READY_POLL_S)

    async def _run_start(self) -> None:
        self._started_at = self.now()
        self.stalled_progress = None
        self.mission_plan = None
        self.supervisor.reset()
        self._watch_all = False
        self._v_max = None
        self._rejoining = {}
        self._reengage_hold = {}
        sysids = await self._wait_ready()
        self.sysids = sysids
        snap = self.bridge.snapshot()
        assert self.spec is not None     # "start" needs a mission (the machine refuses it)
        high = pacing.AIRBORNE_FRACTION * self.spec.altitude_m
        airborne = {s for s in sysids if -snap[s].position[2] > high and snap[s].armed}
        self._ground_z = {s: float(snap[s].position[2]) for s in sysids if s not in airborne}
        self._hold = {s: tuple(snap[s].position) for s in sysids}
        await self._build_controller(sysids)
        self._say(f"streaming setpoints to {len(sysids)} vehicles before the mode switch")
        await self._sleep_sim(STREAM_LEAD_S)
        sysids = await self._switch_mode(sysids)
        sysids = await self._arm(sysids, airborne)
        self._event("ready", f"{len(sysids)} vehicles armed in offboard/guided")
        self._start_supervision()
        await self._take_off(sysids, airborne)
        self._event("airborne", "formation altitude reached")
        await self._fly()

    async def _build_controller(self, sysids: tuple[int, ...]) -> None:
        """Build the solver for the take-off (which the flight then reuses with its offsets)
        and for the join's and the landing's speed limit while still on the ground: a build
        takes 0.1-0.3 s, more than a tick's deadline, so a tick that had to build flew late."""
        if self.prepare_controller is None or self.spec is None:
            return
        self._say("building the controller")
        plan = build_takeoff_plan(sysids, self._positions(sysids), self.spec.altitude_m,
                                  self.config.climb_speed)
        ids = frozenset(sysids)
        why = await self.prepare_controller([
            ControlDemand(plan=plan, controlled=ids, v_max=self.config.join_speed),
            ControlDemand(plan=plan, controlled=ids)])
        if why is not None:
            self.emit("mission_state", f"controller not built ahead of flight ({why}): the "
                      "first tick builds it", "warning", None)
        else:
            self.emit("mission_state", f"controller built for {len(sysids)} vehicles",
                      "info", None)

    def _start_supervision(self) -> None:
        old = self._supervise_task
        if old is None or old.done():
            self._supervise_task = asyncio.create_task(self._reengage_loop(), name="reengage")

    async def _switch_mode(self, sysids: tuple[int, ...]) -> tuple[int, ...]:
        pending = list(sysids)
        outcomes: Mapping[int, Any] = {}
        for _attempt in range(pacing.MODE_ATTEMPTS):
            outcomes = await self.bridge.for_all("set_offboard", pending)
            for s in pending:
                if _ok(outcomes.get(s)):
                    self.supervisor.engage(s, self.now())
            pending = [s for s in pending if not _ok(outcomes.get(s))]
            if not pending:
                return sysids
            await self._sleep_sim(pacing.MODE_RETRY_S)
        bad = {s: "mode switch refused: " + _details(outcomes, [s]) for s in pending}
        return self._drop(sysids, bad, len(sysids))

    async def _arm(self, sysids: tuple[int, ...], airborne: set[int]) -> tuple[int, ...]:
        deadline = self.now() + self.config.arm_timeout_s
        pending = [s for s in sysids if not self.bridge.snapshot()[s].armed]
        while pending:
            outcomes = await self.bridge.for_all("arm", pending)
            pending = [s for s in pending if not _ok(outcomes.get(s))]
            if not pending:
                return sysids
            self._say("arming refused, retrying: " + _details(outcomes, pending), "warning")
            if self.now() > deadline:
                bad = {s: "arming refused: " + _details(outcomes, [s]) for s in pending}
                keep = self._drop(sysids, bad, len(sysids))
                # Armed on the ground for nothing: put the left-out ones back in their mode.
                await self.bridge.for_all("disarm", [s for s in pending
                                                     if s not in airborne])
                return keep
            await self._sleep_sim(pacing.ARM_RETRY_S)
        return sysids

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
        self.set_plan(plan, self.now())
        self._say(f"climbing to {alt:g} m")
        deadline = self.now() + self.config.takeoff_timeout_s
        while True:
            usable_now = self._usable()
            alts = {s: -usable_now[s].position[2] for s in sysids if s in usable_now}
            joined = {s for s in ardu if alts.get(s, 0.0) >= pacing.TAKEOFF_REACHED_FRACTION * alt}
            self._send = frozenset(s for s in sysids if s not in ardu or s in joined)
            if alts and all(a >= pacing.TAKEOFF_REACHED_FRACTION * alt for a in alts.values()):
                return
            if self.now() > deadline:
                # Which vehicles lag, and whether the controller could keep up: a starved
                # loop (late solves on most ticks) is another cause than one stuck vehicle.
                low = sorted(alts, key=alts.__getitem__)[:3]
                lowest = ", ".join(f"vehicle {s} at {alts[s] + 0.0:.1f} m" for s in low)  # no -0.0
                why = self.overload()
                raise MissionFailed(
                    f"takeoff: formation altitude {alt} m not reached in "
                    f"{self.config.takeoff_timeout_s} s"
                    + (f" (lowest: {lowest})" if lowest else "") + (f"; {why}" if why else ""))
            await self._sleep_sim(pacing.PHASE_POLL_S)

    async def _fly(self) -> None:
        assert self.spec is not None
        usable_now = self._usable()
        sysids = tuple(s for s in self.sysids if s in usable_now)
        plan = build_mission_plan(self.spec, self.sysids, self._positions(sysids),
                                  self.load_reference)
        self._send = frozenset(self.sysids)
        plan = await self._join(plan)
        while self.state == S.PAUSED:     # paused while joining: the mission starts on resume
            await self._sleep_sim(pacing.PHASE_POLL_S)
        if self.state != S.FLYING:
            return
        self.mission_plan = plan
        self.on_mission_plan(plan, self.now())
        self.set_plan(plan, self.now())
        self._say("flying the mission")
        while True:
            await self._sleep_sim(pacing.PHASE_POLL_S)
            # The machine's, read afresh: an operator command may have changed it meanwhile
            # (mypy would keep ``self.state`` narrowed to FLYING across the await).
            state = self.machine.state
            if state == S.PAUSED:
                continue
            if state != S.FLYING:
                return
            if not self._usable().keys() & set(self.sysids):
                raise MissionFailed("every vehicle of the mission is lost")
            if self._last_tick_t is None or self.now() - self._last_tick_t > TICK_STALL_S:
                self._say("the control loop is not ticking: the reference waits", "error")
            elif not self._flown:
                self._say("no vehicle under mission control: the reference waits "
                          + "; ".join(f"vehicle {s} {w}"
                                      for s, w in self.supervisor.released.items()), "warning")
            else:
                self._say("flying the mission")
            t = self._flown_ref_t
            if t < plan.duration:
                continue
            err = self.formation_error()
            settled = err is not None and err <= self.config.goal_tolerance_m
            if settled or t > plan.duration + self.config.settle_timeout_s:
                break
        why = "goal reached" if settled else f"reference ended; formation error {err} m"
        self.set_plan(build_hold_plan(plan, plan.goal), self.now())
        if self.spec.end == "land":
            self._event("reached_land", why)
            await self._run_land(hold_first=False)
        else:
            self._event("reached_hold", why)

    # ---- mode and link awareness ---------------------------------------------------------
    async def _reengage_loop(self) -> None:
        """Vehicles released while flying are taken back once usable again (policy)."""
        retry: dict[int, float] = {}
        while True:
            await self._sleep_sim(pacing.READY_POLL_S)
            if self.state not in (S.FLYING, S.PAUSED, S.HOLDING) or not self.reengage \
                    or self.plan is None:
                continue
            snap = self.bridge.snapshot()
            for s in list(self.supervisor.released):
                st = snap.get(s)
                if (s not in self.sysids or not usable(st) or not frame_known(st)
                        or not st.armed or st.landed_state == "on_ground"
                        or self.now() < retry.get(s, 0.0)):
                    continue
                await self._reengage(s, st)
                if s in self.supervisor.released:
                    retry[s] = self.now() + REENGAGE_RETRY_S

    async def _reengage(self, sysid: int, state: Any) -> None:
        """Setpoint stream first (PX4 needs one to accept OFFBOARD), then the mode."""
        self.emit("vehicle_reengaging", f"vehicle {sysid} is back "
                  f"({self.supervisor.released.get(sysid)}): re-engaging", "info", sysid)
        self._reengage_hold[sysid] = tuple(state.position)
        try:
            await self._sleep_sim(STREAM_LEAD_S)
            out = await self.bridge.set_offboard(sysid)
        finally:
            self._reengage_hold.pop(sysid, None)
        if _ok(out):
            self.supervisor.engage(sysid, self.now())
            self._rejoining[sysid] = self.now() + REJOIN_S
            self.emit("vehicle_reengaged", f"vehicle {sysid} re-engaged: re-joining the "
                      f"formation at {self.config.join_speed:g} m/s", "info", sysid)
        else:
            self.emit("command_failed", f"vehicle {sysid}: re-engagement refused: "
                      f"{_details({sysid: out}, [sysid])}", "warning", sysid)

    async def _run_disarm(self) -> None:
        """Stop preparing: disarm what is on the ground; never an airborne vehicle, which is
        told to hold instead."""
        self._hold = {}
        self.plan = None
        self._send = frozenset()
        self.supervisor.release_all()
        if not self.sysids:
            return
        snap = self.bridge.snapshot()
        aloft = [s for s in self.sysids if s in snap and snap[s].armed
                 and (snap[s].landed_state in ("in_air", "takeoff", "landing")
                      or (getattr(snap[s], "relative_alt", None) or 0.0) > pacing.ALOFT_MIN_M)]
        ground = [s for s in self.sysids if s not in aloft]
        if ground:
            await self.bridge.for_all("disarm", ground)
        if aloft:
            self.emit("mission_state", f"vehicle(s) {aloft} airborne: told to hold, not "
                      "disarmed", "warning", None)
            await self.bridge.for_all("hold", aloft)

