"""The moves the mission flies with the controller beyond the mission reference: the staged
join into the formation and the formation-aware landing (spread to ground slots, descend
together, hand over to the autopilots' LAND), both on :mod:`service.mission.join`'s geometry.

A mixin of :class:`~service.mission.driver.MissionDriver`: it uses the driver's state (plan,
machine, supervisor, bridge) and is not meant to be used alone.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from service.config import ServiceConfig
from service.control.demand import FlightPlan
from service.mission import join
from service.mission.machine import MissionMachine, MissionState
from service.mission.plan import _initial_rotation, build_hold_plan
from service.mission.spec import MissionSpec
from service.mission.supervision import Supervisor
from service.reference import WaypointReference

S = MissionState
STAGE_TOLERANCE_M = 0.4  # a join / spread stage is reached when every vehicle is this close
STAGE_TIMEOUT_S = 20.0   # ... or after this long (simulated s) plus the time its move takes
ABORT_HOLD_S = 2.0       # hold before landing on abort, simulated s
DISARM_WAIT_S = 15.0     # after touchdown, separation is scored until disarm or this long
# Landing: the fleet first spreads to ground slots when two vehicles are closer than the safety
# footprint plus this fraction of the formation spacing (vehicles this close would touch down
# in each other's downwash); farther apart, they descend where they are.
SPREAD_FRACTION = 0.3


class MissionFailed(Exception):
    """A vehicle could not be prepared or flown (the mission goes to landing/aborted)."""


class FormationMoves(ABC):
    """Join and landing, flown as sequences of plans handed to the control tick."""

    bridge: Any
    now: Callable[[], float]
    config: ServiceConfig
    machine: MissionMachine
    supervisor: Supervisor
    spec: MissionSpec | None
    plan: FlightPlan | None
    sysids: tuple[int, ...]
    safety: Callable[[], tuple[float, float]]
    emit: Callable[[str, str, str, int | None], None]
    _send: frozenset[int]
    _v_max: float | None
    _joining: bool
    _watch_all: bool
    _ground_z: dict[int, float]
    _phase_start: float

    # Provided by the driver.
    @property
    @abstractmethod
    def state(self) -> MissionState: ...  # pragma: no cover
    @abstractmethod
    def _say(self, message: str, level: str = "info") -> None: ...  # pragma: no cover
    @abstractmethod
    def _event(self, name: str, message: str = "") -> None: ...  # pragma: no cover
    @abstractmethod
    def set_plan(self, plan: FlightPlan, phase_start: float) -> None: ...  # pragma: no cover
    @abstractmethod
    async def _sleep_sim(self, seconds: float) -> None: ...  # pragma: no cover
    @abstractmethod
    def _usable(self) -> dict[int, Any]: ...  # pragma: no cover
    @abstractmethod
    def _positions(self, sysids: tuple[int, ...]) -> np.ndarray: ...  # pragma: no cover

    def _flown_ids(self) -> tuple[int, ...]:
        usable_now = self._usable()
        return tuple(s for s in self.sysids if s in self.supervisor.engaged and s in usable_now)

    async def _fly_stages(self, goal_positions: np.ndarray, ids: tuple[int, ...],
                          base: FlightPlan, point: np.ndarray, what: str) -> np.ndarray:
        """Move ``ids`` to ``goal_positions`` (rows assigned by CAPT; returned in ``ids`` order)
        in stages along synchronised straight lines, holding each under the controller."""
        start = self._positions(ids)
        order = join.assign(start, goal_positions)
        goal: np.ndarray = np.asarray(goal_positions, float)[order]
        layouts = join.stages(start, goal)
        others = tuple(s for s in base.sysids if s not in ids)
        self._v_max = self.config.join_speed
        try:
            for k, layout in enumerate(layouts, 1):
                offsets = np.vstack([layout - point, base.offsets_for(others)]) if others \
                    else layout - point
                stage = FlightPlan(WaypointReference(np.asarray(point, float)[None, :]),
                                   (*ids, *others), offsets, base.waypoints,
                                   base.obstacle_shift, np.asarray(point, float))
                self.set_plan(stage, self.now())
                self._say(f"{what}: stage {k} of {len(layouts)}")
                step = float(np.linalg.norm(layout - start, axis=1).max())
                deadline = self.now() + STAGE_TIMEOUT_S + step / self.config.join_speed
                start = layout
                while True:
                    await self._sleep_sim(0.1)
                    if self.state == S.PAUSED:
                        deadline += 0.1
                        continue
                    flown = [s for s in self._flown_ids() if s in ids]
                    if not flown:
                        break
                    here = self._positions(tuple(flown))
                    there = layout[[ids.index(s) for s in flown]]
                    if (np.linalg.norm(here - there, axis=1).max() <= STAGE_TOLERANCE_M
                            or self.now() > deadline):
                        break
        finally:
            self._v_max = None
        return goal

    async def _join(self, plan: FlightPlan) -> FlightPlan:
        """Bring the fleet from where it is into the first slots of ``plan`` (re-assigned in
        3-D, CAPT), in stages; returns the plan with that assignment."""
        ids = self._flown_ids()
        if len(ids) < 2:
            return plan
        point = plan.reference.sample(np.array([0.0]))[0][0]
        rot = _initial_rotation(plan.reference)
        slots = point + plan.offsets_for(ids) @ rot.T
        order = join.assign(self._positions(ids), slots)
        offsets = plan.offsets.copy()
        index = {s: i for i, s in enumerate(plan.sysids)}
        mine = plan.offsets_for(ids)
        for i, s in enumerate(ids):
            offsets[index[s]] = mine[order[i]]
        plan = replace(plan, offsets=offsets)
        if not join.stages(self._positions(ids), slots[order]):
            return plan
        self._joining = True
        try:
            await self._fly_stages(slots, ids, plan, point, "joining the formation")
        finally:
            self._joining = False
        return plan

    # ---- landing -------------------------------------------------------------------------
    async def _run_land(self, hold_first: bool) -> None:
        if hold_first and self.plan is not None:
            point = self.plan.reference.sample(
                np.array([max(0.0, self.now() - self._phase_start)]))[0][0]
            self.set_plan(build_hold_plan(self.plan, point), self.now())
            self._send = frozenset(self.sysids)
            await self._sleep_sim(ABORT_HOLD_S)
        if self.plan is not None and self._flown_ids():
            try:
                await self._formation_descent()
            except MissionFailed as exc:
                self.emit("command_failed", f"formation landing: {exc}; the autopilots land "
                          "where they are", "error", None)
        await self._hand_over_landing()

    async def _formation_descent(self) -> None:
        """Spread to ground slots at the current altitude, then descend together."""
        assert self.plan is not None
        r_drone, margin = self.safety()
        footprint = 2.0 * r_drone + margin
        ids = self._flown_ids()
        pos = self._positions(ids)
        point = pos.mean(axis=0)
        spacing = self.spec.spacing_m if self.spec is not None else MissionSpec.spacing_m
        layout = join.ground_layout(pos - point, footprint, spacing)
        ground = {s: self._ground_z.get(s, float(np.mean(list(self._ground_z.values()) or [0.0])))
                  for s in ids}
        g_mean = float(np.mean(list(ground.values())))
        goal = point + layout
        base = self.plan
        crowded = len(ids) >= 2 and (
            join.horizontal_separation(pos) < footprint + SPREAD_FRACTION * spacing)
        if crowded:
            goal_assigned = await self._fly_stages(goal, ids, base, point, "landing: spreading "
                                                   "to ground slots")
        else:
            goal_assigned = pos
        # Descend together: ground slots at the height of each vehicle's own ground.
        offsets = goal_assigned - point
        offsets[:, 2] = [ground[s] - g_mean for s in ids]
        top = np.array([point[0], point[1], point[2]])
        bottom = np.array([point[0], point[1], g_mean - self.config.land_handover_m])
        if top[2] >= bottom[2]:
            return              # already at the handover height
        ref = WaypointReference(np.stack([top, bottom]), self.config.land_descent_speed,
                                accel=0.5)
        plan = FlightPlan(ref, ids, join.body_offsets_for_descent(offsets), base.waypoints,
                          base.obstacle_shift, bottom)
        self._send = frozenset(ids)
        self.set_plan(plan, self.now())
        self._v_max = self.config.join_speed
        self._say(f"landing: descending together to {self.config.land_handover_m:g} m")
        deadline = self.now() + plan.duration + STAGE_TIMEOUT_S
        try:
            while self.now() < deadline:
                await self._sleep_sim(0.1)
                if self.now() - self._phase_start < plan.duration:
                    continue
                flown = self._flown_ids()
                if not flown:
                    return
                heights = [ground[s] - self._positions((s,))[0][2] for s in flown]
                if max(heights) <= self.config.land_handover_m + 0.3:
                    return
        finally:
            self._v_max = None

    async def _hand_over_landing(self) -> None:
        """The autopilots land (LAND mode) from where they are; separation is still scored."""
        self.plan = None
        self._send = frozenset()
        self._watch_all = True
        self.supervisor.release_all()
        sysids = tuple(s for s in self.sysids if s in self._usable())
        self._say("landing: handed over to the autopilots' land")
        outcomes = await self.bridge.for_all("land", sysids)
        bad = [s for s in sysids if not _ok(outcomes.get(s))]
        if bad:
            self.emit("command_failed", "land refused: " + _details(outcomes, bad), "error", None)
        deadline = self.now() + self.config.takeoff_timeout_s
        try:
            while True:
                usable_now = self._usable()
                flying = [s for s in sysids if s in usable_now and usable_now[s].armed
                          and usable_now[s].landed_state != "on_ground"]
                if not flying:
                    break
                if self.now() > deadline:
                    raise MissionFailed(f"landing not confirmed by vehicle(s) {flying}")
                await self._sleep_sim(0.2)
            # Scored until disarmed: a vehicle that touched down is still a body.
            disarm_by = self.now() + DISARM_WAIT_S
            while any(usable_now[s].armed for s in sysids if s in usable_now) \
                    and self.now() < disarm_by:
                await self._sleep_sim(0.2)
                usable_now = self._usable()
        finally:
            self._watch_all = False
        self._event("landed", "all vehicles on the ground")



def _ok(outcome: Any) -> bool:
    return outcome is not None and not isinstance(outcome, BaseException) and bool(outcome.ok)


def _details(outcomes: Any, sysids: list[int]) -> str:
    parts = []
    for s in sysids:
        o = outcomes.get(s)
        detail = str(o) if isinstance(o, BaseException) else (o.detail if o else "no answer")
        parts.append(f"vehicle {s}: {detail}")
    return "; ".join(parts)
