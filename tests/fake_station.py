"""A small fake of the service behind the real app (``service.app.create_app``), for the
dashboard tests and bench: it implements :class:`service.station.Station` with a closed-form
fleet (drones on a square formation about a reference moving along the mission's waypoints)
instead of MAVLink, a solver and stub vehicles.

Everything the API does is the real code (routes, validation, errors, auth, the WS); so are the
parts of the service that need no vehicles: the controller settings, the obstacle store, the
mission state machine and spec, the state frame, the safety warnings (``LoopMetrics``), the
recordings directory. Only the flight itself is made up, which also lets the replay "seek".
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavlink_bridge import VehicleState
from mavlink_bridge.codec import Encoder, mavlink
from mavlink_bridge.tlog import TlogWriter
from service import frames
from service.broadcast import Broadcast
from service.config import ServiceConfig
from service.control.loop import TickReport
from service.control.metrics import LoopMetrics
from service.control.obstacles import ObstacleRecord, ObstacleStore
from service.control.settings import ControllerSettings
from service.errors import Conflict, InvalidField
from service.mission.machine import MissionMachine
from service.mission.machine import MissionState as S
from service.mission.spec import MissionSpec, Waypoint
from service.mpc import Cylinder, MPCConfig, Prism
from service.recording import resolve
from service.station import (
    CommandResult,
    FleetOp,
    FleetView,
    Json,
    MissionCommand,
    MissionReport,
    Origin,
    ReplayCommand,
)

ORIGIN: Origin = (47.397742, 8.545594, 488.0)
RECORDING = "fake-flight.tlog"
RECORDING_S = 60
TAKEOFF_S = 1.0        # mission s in preparing + taking off before "flying"
LANDING_S = 1.0
SCENARIO_OBSTACLES = (
    Cylinder("s1", (20.0, 1.0), 2.0),
    Cylinder("s2", (40.0, 15.0), 1.5, velocity=(0.0, -0.4)),
    Prism("s3", ((28.0, -8.0), (32.0, -8.0), (31.0, -4.0), (27.0, -5.0))),
)


def write_recording(record_dir: Path) -> Path:
    """A real .tlog of RECORDING_S seconds (one PX4 quadrotor's heartbeats, once a second)."""
    path = record_dir / RECORDING
    record_dir.mkdir(parents=True, exist_ok=True)
    enc = Encoder(1, 1)
    beat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                             mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                             mavlink.MAV_STATE_STANDBY, 3)
    t0 = time.time() - RECORDING_S
    with TlogWriter(path) as w:
        for k in range(RECORDING_S + 1):
            w.write(enc.encode(beat), t0 + k)
    return path


@dataclass
class FakeFleet:
    """Where drone ``i`` is at mission time ``t``: a closed form, so any t can be shown."""

    count: int = 4
    spacing: float = 3.0
    waypoints: list[tuple[float, float, float]] = field(
        default_factory=lambda: [(0.0, 0.0, -5.0), (40.0, 0.0, -5.0), (40.0, 30.0, -5.0)])
    speed: float = 2.0

    def length(self) -> float:
        return sum(math.dist(a[:2], b[:2])
                   for a, b in zip(self.waypoints, self.waypoints[1:], strict=False))

    def reference(self, t: float) -> tuple[list[float], list[float]]:
        s = max(0.0, t) * self.speed
        for a, b in zip(self.waypoints, self.waypoints[1:], strict=False):
            seg = math.dist(a[:2], b[:2])
            if s <= seg and seg > 0:
                u = s / seg
                return ([a[k] + (b[k] - a[k]) * u for k in range(3)],
                        [(b[k] - a[k]) / seg * self.speed for k in range(3)])
            s -= seg
        return list(map(float, self.waypoints[-1])), [0.0, 0.0, 0.0]

    def offset(self, i: int) -> tuple[float, float]:
        side = max(1, math.ceil(math.sqrt(self.count)))
        return ((i // side - (side - 1) / 2) * self.spacing,
                (i % side - (side - 1) / 2) * self.spacing)

    def drone(self, i: int, t: float, flying: bool) -> tuple[list[float], list[float]]:
        home = (0.0, i * 5.0, 0.0)
        if not flying:
            return list(home), [0.0, 0.0, 0.0]
        rp, rv = self.reference(t)
        ox, oy = self.offset(i)
        w = 0.4 * math.sin(0.7 * t + i)
        u = min(1.0, t / 4.0)  # the first seconds blend from home into the formation
        target = (rp[0] + ox + w, rp[1] + oy, rp[2])
        return ([h + (g - h) * u for h, g in zip(home, target, strict=True)],
                [rv[0] + 0.28 * math.cos(0.7 * t + i), rv[1], 0.0])


def vehicle_state(sysid: int, position: list[float], velocity: list[float],
                  armed: bool, flying: bool) -> VehicleState:
    return VehicleState(
        sysid=sysid, autopilot="px4", mode="OFFBOARD" if flying else "AUTO.LOITER",
        custom_mode=0, armed=armed, landed_state="in_air" if flying else "on_ground",
        position=(position[0], position[1], position[2]),
        velocity=(velocity[0], velocity[1], velocity[2]), lat=None, lon=None, alt_amsl=None,
        relative_alt=None, battery_voltage=16.2, battery_remaining=87, heartbeat_age_s=0.4,
        lost=False, last_position_time=time.monotonic(), link=f"udpin://127.0.0.1:{14540 + sysid}",
        setpoint_rate_hz=10.0 if flying else 0.0, command_rtt_ms=12.0, packets_in=100,
        packets_out=50, drops=0)


class FakeStation:
    """``Station`` over a :class:`FakeFleet`; ``run()`` publishes a state frame per tick."""

    def __init__(self, record_dir: Path, *, count: int = 4, tick_hz: float = 10.0,
                 token: str | None = None, spacing: float = 3.0, horizon: int = 20) -> None:
        # A token means "bound off loopback": the API then asks for it.
        self.config = ServiceConfig(host="0.0.0.0" if token else "127.0.0.1", token=token,
                                    record_dir=record_dir, origin=ORIGIN, tick_hz=tick_hz,
                                    safety_separation_m=0.8)
        self.token = token
        self.settings = ControllerSettings(
            MPCConfig(horizon=horizon, control_horizon=10, avoidance="polyhedral"), tick_hz)
        self.obstacles = ObstacleStore()
        self.obstacles.load_scenario(SCENARIO_OBSTACLES)
        self.hub = Broadcast()
        self.fleet = FakeFleet(count, spacing)
        self.machine = MissionMachine()
        self.spec: MissionSpec | None = MissionSpec(
            type="waypoints", altitude_m=5.0,
            waypoints=tuple(Waypoint(p, self.fleet.speed) for p in self.fleet.waypoints),
            spacing_m=spacing)
        self.armed = False
        self.t_mission = 0.0          # mission time flown so far
        self.t_state = 0.0            # time in the current (preparing/landing) state
        self.replay: Json | None = None
        self.loop_metrics = LoopMetrics(tick_hz=tick_hz, deadline_ms=1000.0 / tick_hz)
        self.loop_metrics.separation_limit_m = self.config.safety_separation_m or 0.6
        self.loop_metrics.clearance_limit_m = self.settings.config.avoidance_params.r_drone
        self._paths = frames.PathThrottle()
        self._t0 = time.monotonic()
        write_recording(record_dir)

    # ---- the made-up flight --------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self._t0

    def emit(self, kind: str, message: str, level: str = "info", vehicle: int | None = None,
             **extra: object) -> None:
        self.hub.publish({"type": "event", "t": round(self.now(), 3), "kind": kind,
                          "vehicle": vehicle, "message": message, "level": level})

    def _event(self, name: str) -> None:
        tr = self.machine.event(name)
        self.emit("mission_state", f"{tr.before.value} -> {tr.after.value}")

    def _flying(self) -> bool:
        return self.replay is not None or self.machine.state in (
            S.TAKING_OFF, S.FLYING, S.PAUSED, S.HOLDING, S.LANDING)

    def step(self, dt: float) -> None:
        state = self.machine.state
        self.t_state += dt
        if state == S.PREPARING and self.t_state >= TAKEOFF_S / 2:
            self.armed, self.t_state = True, 0.0
            self._event("ready")
        elif state == S.TAKING_OFF and self.t_state >= TAKEOFF_S / 2:
            self._event("airborne")
        elif state == S.FLYING:
            self.t_mission += dt
            if self.progress() >= 1.0:
                self._event("reached_hold")
        elif state == S.LANDING and self.t_state >= LANDING_S:
            self.armed = False
            self._event("landed")
        r = self.replay
        if r is not None and not r["paused"]:
            r["position_s"] = min(r["duration_s"], r["position_s"] + dt * r["speed"])

    def snapshot(self) -> dict[int, VehicleState]:
        t = self.replay["position_s"] if self.replay is not None else self.t_mission
        flying = self._flying()
        return {i + 1: vehicle_state(i + 1, *self.fleet.drone(i, t, flying),
                                     armed=self.armed or flying, flying=flying)
                for i in range(self.fleet.count)}

    def report(self, tick: int) -> TickReport:
        t = self.replay["position_s"] if self.replay is not None else self.t_mission
        flying = self._flying()
        snap = self.snapshot()
        dt = 1.0 / self.config.tick_hz
        horizon = self.settings.config.horizon
        inputs = {s: [-0.2 * math.cos(0.7 * t + s - 1), 0.0, 0.0] if flying else [0.0] * 3
                  for s in snap}
        plans = {s: [self.fleet.drone(s - 1, t + k * dt, True)[0] for k in range(1, horizon + 1)]
                 for s in snap} if flying else {}
        obstacles = self.obstacles.list(self.now())
        positions = np.array([st.position for st in snap.values()], float)
        warnings = self.loop_metrics.update_safety(tuple(snap), positions,
                                               [o.to_mpc() for o in obstacles])
        rp, rv = self.fleet.reference(t)
        return TickReport(tick=tick, t=t, snapshot=snap, sysids=tuple(snap), inputs=inputs,
                          plans=plans, ref_position=rp, ref_velocity=rv, obstacles=obstacles,
                          source="solve" if flying else None, warnings=warnings)

    async def run(self) -> None:
        """A state frame per tick, on a fixed schedule (not sleep-after-work)."""
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.tick_hz
        next_at = loop.time()
        tick = 0
        while True:
            tick += 1
            self.step(period)
            m = self.loop_metrics
            m.ticks = tick
            m.solve_ms.add(4.0 + 2.0 * math.sin(self.now()) + self.fleet.count * 0.2)
            m.formation_error_m = abs(0.4 * math.sin(0.7 * self.t_mission))
            self.hub.publish(frames.state_frame(
                self.report(tick), metrics=m, plan=None, mission_plan=None,
                mission_state=self.machine.state.value, progress=self.progress(),
                obstacles=self.obstacles,
                sensing_range_m=self.settings.config.avoidance_params.sensing_range,
                replay=self.replay_status() if self.replay is not None else None,
                paths=self._paths))
            next_at += period
            await asyncio.sleep(max(0.0, next_at - loop.time()))

    def progress(self) -> float:
        length = self.fleet.length()
        return 0.0 if length <= 0 else min(1.0, self.t_mission * self.fleet.speed / length)

    # ---- Station: fleet ------------------------------------------------------------------
    def fleet_view(self) -> FleetView:
        return FleetView(vehicles=self.snapshot(), response_models={}, origin=ORIGIN)

    def fleet_origin(self) -> Origin | None:
        return ORIGIN

    async def fleet_command(self, command: FleetOp, ids: list[int] | None,
                            altitude_m: float | None) -> list[CommandResult]:
        known = sorted(self.snapshot())
        ids = known if ids is None else ids
        if any(i not in known for i in ids):
            raise InvalidField("ids", f"unknown vehicle id(s); known: {known}")
        self.armed = command in ("arm", "takeoff")
        return [CommandResult(i, command, True, "accepted") for i in ids]

    # ---- Station: mission ----------------------------------------------------------------
    def mission_status(self) -> MissionReport:
        allowed = self.machine.allowed()
        if self.replay is not None:
            allowed = [c for c in allowed if c != "start"]
        return MissionReport(state=self.machine.state.value, spec=self.spec,
                             progress=self.progress(), elapsed_s=self.t_mission,
                             message=self.machine.message, allowed=allowed)

    def set_mission(self, spec: MissionSpec) -> None:
        self.machine.command("set")
        self.spec = spec
        if spec.waypoints:
            self.fleet.waypoints = [w.position for w in spec.waypoints]
            self.fleet.speed = spec.waypoints[-1].speed
        self.t_mission = 0.0
        self.emit("mission_state", f"mission set: {spec.type}")

    def mission_command(self, command: MissionCommand) -> None:
        if command == "start" and self.replay is not None:
            raise Conflict("cannot start a mission while a replay is running")
        tr = self.machine.command(command, has_mission=self.spec is not None)
        if command == "start":
            self.t_mission = 0.0
        self.t_state = 0.0
        self.emit("mission_state", f"{tr.before.value} -> {tr.after.value}")

    # ---- Station: obstacles --------------------------------------------------------------
    def add_obstacle(self, record: ObstacleRecord) -> ObstacleRecord:
        rec = self.obstacles.add(record, self.now())
        self.emit("obstacle", f"obstacle {rec.id} added")
        return self.obstacles.get(rec.id, self.now())

    def move_obstacle(self, obstacle_id: str, record: ObstacleRecord) -> ObstacleRecord:
        rec = self.obstacles.put(obstacle_id, record, self.now())
        self.emit("obstacle", f"obstacle {obstacle_id} moved")
        return rec

    def remove_obstacle(self, obstacle_id: str) -> None:
        self.obstacles.delete(obstacle_id)
        self.emit("obstacle", f"obstacle {obstacle_id} removed")

    # ---- Station: recordings and replay --------------------------------------------------
    def live_recording(self) -> tuple[Path, int] | None:
        return None

    def replay_status(self) -> Json:
        return dict(self.replay) if self.replay is not None else {"active": False}

    async def start_replay(self, name: str, speed: float, shadow: bool) -> Json:
        if self.replay is not None:
            raise Conflict("a replay is already running: stop it first")
        if self.machine.state not in (S.IDLE, S.COMPLETED, S.ABORTED):
            raise Conflict(f"cannot replay while the mission is {self.machine.state.value}")
        resolve(self.config.record_dir, name)
        self.replay = {"active": True, "name": name, "speed": speed, "position_s": 0.0,
                       "duration_s": float(RECORDING_S), "paused": False, "shadow": shadow}
        self.emit("replay", f"replay of {name} started")
        return self.replay_status()

    def _playing(self) -> Json:
        if self.replay is None:
            raise Conflict("no replay is running")
        return self.replay

    async def replay_command(self, command: ReplayCommand) -> Json:
        r = self._playing()
        if command == "stop":
            self.replay = None
        else:
            r["paused"] = command == "pause"
        return self.replay_status()

    def set_replay_speed(self, speed: float) -> Json:
        self._playing()["speed"] = speed
        return self.replay_status()

    def seek_replay(self, position_s: float) -> Json:
        r = self._playing()
        r["position_s"] = max(0.0, min(r["duration_s"], position_s))
        return self.replay_status()

    # ---- Station: controller kind and engine ---------------------------------------------
    controller_kind = "centralized"
    engine_kind = "local"

    async def switch_controller(self, controller: str, engine: str) -> None:
        self.controller_kind, self.engine_kind = controller, engine

    # ---- Station: status -----------------------------------------------------------------
    def metrics(self) -> Json:
        return dict(self.loop_metrics.as_dict())

    def health(self) -> Json:
        return {"status": "healthy", "reasons": [],
                "loop": {"running": True, "ticking": True, "ticks": self.loop_metrics.ticks},
                "mission": {"state": self.machine.state.value, "message": self.machine.message}}
