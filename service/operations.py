"""What an operator does to the fleet and the mission (the API's commands), and the rules that
keep those commands from fighting the controller, a replay, or a stalled control loop."""

from __future__ import annotations

from collections.abc import Callable

from mavlink_bridge import Bridge, BridgeEvent, CommandOutcome
from service.control.identification import VehicleModels
from service.control.loop import LOST_COAST_S
from service.control.obstacles import LostVehicles
from service.errors import Conflict, InvalidField
from service.frames import obstacle_json
from service.mission.driver import MissionDriver
from service.mission.machine import ACTIVE
from service.mission.machine import MissionState as S
from service.mission.spec import MissionSpec
from service.playback import Playback
from service.station import (
    Admission,
    CommandResult,
    FleetOp,
    FleetView,
    MissionCommand,
    MissionReport,
)

Emit = Callable[..., None]
# A mission that moved on while the watchdog holds the fleet (a take-off begun by the start
# sequence) is stopped too: it must not claim to fly while the vehicles are held.
STALL_STOPS = (S.TAKING_OFF, S.FLYING, S.PAUSED)
REPLAY_ALLOWED = (S.IDLE, S.COMPLETED, S.ABORTED)


def settle_with_mission(mission: MissionDriver, command: FleetOp, ids: list[int],
                        known: list[int]) -> None:
    """A direct fleet command while a mission owns the vehicles: hold and land for the whole
    fleet hand the vehicles to their autopilots (the mission stops sending and ends aborted);
    anything else would fight the controller or endanger an airborne vehicle, so it is refused."""
    if mission.state not in ACTIVE:
        return
    state = mission.state.value
    if command in ("hold", "land"):
        if sorted(ids) != known:
            raise Conflict(f"cannot {command} part of the fleet while the mission is {state}: "
                           f"the controller flies all vehicles together; {command} the whole "
                           "fleet, or pause/abort the mission")
        mission.hand_over(f"operator sent {command} to the fleet: autopilots in control")
        return
    raise Conflict(f"cannot {command} while the mission is {state}: pause, abort or land the "
                   "mission first")


class Operations:
    def __init__(self, bridge: Bridge, mission: MissionDriver, playback: Playback,
                 models: VehicleModels, lost: LostVehicles, *, altitude_m: float,
                 expected_vehicles: int, emit: Emit) -> None:
        self.bridge = bridge
        self.lost = lost
        self.mission = mission
        self.playback = playback
        self.models = models
        self.altitude_m = altitude_m
        self.expected_vehicles = expected_vehicles
        self.emit = emit

    # ---- fleet ---------------------------------------------------------------------------
    def shown(self) -> Bridge:
        """The bridge whose vehicles are shown: the replay's while one runs."""
        return self.playback.bridge or self.bridge

    def fleet_view(self) -> FleetView:
        bridge = self.shown()
        snap = bridge.snapshot()
        stats = bridge.stats()
        return FleetView(
            vehicles=snap,
            response_models={s: self.models.to_json(s, st.autopilot) for s, st in snap.items()},
            origin=bridge.origin,
            admission=Admission(tuple(stats.candidates), stats.unadmitted_frames,
                                stats.sources))

    async def fleet_command(self, command: FleetOp, ids: list[int] | None,
                            altitude_m: float | None) -> list[CommandResult]:
        if self.playback.active is not None:
            raise Conflict("a replay is running: vehicle commands are disabled until it stops")
        snap = self.bridge.snapshot()
        ids = sorted(snap) if ids is None else ids
        unknown = [i for i in ids if i not in snap]
        if unknown:
            raise InvalidField("ids", f"unknown vehicle id(s) {unknown}; known: {sorted(snap)}")
        settle_with_mission(self.mission, command, ids, sorted(snap))
        if command == "takeoff":
            outcomes = await self.bridge.for_all(command, ids,
                                                 altitude_m=altitude_m or self.altitude_m)
        else:
            outcomes = await self.bridge.for_all(command, ids)
        return [self._result(command, sysid, outcomes.get(sysid)) for sysid in ids]

    def _result(self, command: FleetOp, sysid: int,
                outcome: CommandOutcome | None) -> CommandResult:
        if outcome is None:
            self.emit("command_failed", f"{command} vehicle {sysid}: None", "error", sysid)
            return CommandResult(sysid, command, False, "no outcome")
        if not outcome.ok:
            self.emit("command_failed", f"{command} vehicle {sysid}: {outcome.detail}", "error",
                      sysid)
        return CommandResult(sysid, command, bool(outcome.ok), outcome.detail)

    def check_ready_to_start(self) -> None:
        """Refuse (409) a start with no vehicles, or with vehicles not reporting a position."""
        snap = self.bridge.snapshot()
        live = {s: v for s, v in snap.items() if not v.lost and not v.foreign}
        if not live:
            raise Conflict("cannot start: no vehicle is connected")
        waiting = sorted(s for s, v in live.items() if v.position is None or v.velocity is None)
        if waiting:
            raise Conflict(f"cannot start: vehicle(s) {waiting} report no position yet")
        if len(live) < self.expected_vehicles:
            raise Conflict(f"cannot start: {len(live)} of {self.expected_vehicles} expected "
                           f"vehicles connected")

    # ---- mission -------------------------------------------------------------------------
    def mission_report(self) -> MissionReport:
        drv = self.mission
        allowed = list(drv.machine.allowed())
        if self.playback.active is not None:
            # A replay owns the display and no vehicle is ours to fly: start would answer 409.
            allowed = [c for c in allowed if c != "start"]
        return MissionReport(
            state=drv.state.value, spec=drv.spec, progress=drv.progress(),
            elapsed_s=drv.elapsed(), message=drv.machine.message, allowed=allowed,
            reference_delay_s=round(drv.reference_delay_s, 3),
            controlled=sorted(drv.supervisor.engaged),
            released=dict(sorted(drv.supervisor.released.items())),
            excluded=dict(sorted(drv.supervisor.excluded.items())))

    def set_mission(self, spec: MissionSpec) -> None:
        self.mission.set_mission(spec)

    def mission_command(self, command: MissionCommand) -> None:
        if command == "start":
            if self.playback.active is not None:
                raise Conflict("cannot start a mission while a replay is running")
            self.check_ready_to_start()
        self.mission.command(command)

    def flying(self) -> bool:
        """The mission flies the fleet (setpoints from the controller, in the air)."""
        return self.mission.machine.airborne_control

    def replay_refused(self) -> str | None:
        """Why no replay may start now, or None."""
        if self.mission.state not in REPLAY_ALLOWED:
            return f"cannot replay while the mission is {self.mission.state.value}"
        return None

    # ---- the bridge's events -------------------------------------------------------------
    def bridge_event(self, ev: BridgeEvent) -> None:
        """A vehicle of the mission that is lost becomes an obstacle until it is back."""
        if ev.sysid is None:
            return
        if ev.kind == "link_lost":
            mission = self.mission
            if ev.sysid not in mission.sysids or not mission.plan:
                return
            rec = self.lost.lost(ev.sysid, self.bridge.snapshot().get(ev.sysid))
            if rec is not None:
                assert rec.center is not None and rec.radius is not None
                self.emit("obstacle", f"vehicle {ev.sysid} lost: now an obstacle of radius "
                          f"{rec.radius:.2f} m at ({rec.center[0]:.1f}, {rec.center[1]:.1f}), "
                          f"covering its last position and {LOST_COAST_S:g} s of coasting",
                          "warning", ev.sysid, obstacle=obstacle_json(rec))
        elif ev.kind == "link_regained" and self.lost.regained(ev.sysid):
            self.emit("obstacle", f"vehicle {ev.sysid} is back: no longer an obstacle", "info",
                      ev.sysid)

    # ---- the watchdog's calls ------------------------------------------------------------
    def loop_stalled(self, reason: str, held: list[int]) -> None:
        self.emit("watchdog", f"{reason}: position hold sent to vehicle(s) {held}", "error")
        if self.playback.active is None:
            self.mission.loop_stalled(reason)

    def loop_still_stalled(self, reason: str) -> None:
        if self.playback.active is None and self.mission.state in STALL_STOPS:
            self.mission.loop_stalled(reason)
