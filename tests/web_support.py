"""Helpers for the dashboard tests and bench: a contract-conformant fake service, a launcher for
the real one, and a headless Chromium.

The fake (`FakeService`, `fake_app`) speaks docs/api.md exactly — REST shapes, 401/404/409/422
bodies, WS "state" frames at the tick rate and "event" messages — with a closed-form fleet
(drones on a square formation about a reference moving along waypoints), so the page can be
developed and measured without MAVLink. The browser tests of the flow run against the real
service (`start_service`); the fake covers what loopback service cannot show (the token prompt)
and feeds the FPS bench when 32 stubs are not feasible.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import httpx
from fastapi import Body, FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, model_validator

REPO = Path(__file__).resolve().parents[1]
WEB_DIR = REPO / "web"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
SCREENSHOTS = REPO / "artifacts" / "screenshots"


def free_port() -> int:
    """An ephemeral TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---- the fake service -----------------------------------------------------------------------


class CylinderIn(BaseModel):
    kind: Literal["cylinder", "prism"] = "cylinder"
    center: list[float] | None = None
    radius: float | None = Field(default=None, gt=0)
    vertices: list[list[float]] | None = None
    velocity: list[float] = Field(default_factory=lambda: [0.0, 0.0])
    z_min: float | None = None
    z_max: float | None = None
    source: str | None = None
    id: str | None = None

    @model_validator(mode="after")
    def _shape(self) -> CylinderIn:
        if self.kind == "cylinder" and (
            self.center is None or len(self.center) != 2 or self.radius is None
        ):
            raise ValueError("a cylinder needs center [x, y] and radius > 0")
        if self.kind == "prism" and (self.vertices is None or len(self.vertices) < 3):
            raise ValueError("a prism needs at least 3 vertices")
        return self


class ControllerIn(BaseModel, extra="forbid"):
    formation: Literal["virtual", "consensus"] | None = None
    avoidance: Literal["explicit", "penalty-linear", "log-barrier", "polyhedral"] | None = None
    horizon: int | None = Field(default=None, ge=1, le=200)
    control_horizon: int | None = Field(default=None, ge=1)
    weights: dict[str, Any] | None = None
    limits: dict[str, float] | None = None
    avoidance_params: dict[str, float] | None = None


class WaypointIn(BaseModel):
    position: list[float]
    speed: float = Field(gt=0)


class MissionIn(BaseModel):
    type: Literal["waypoints", "case1", "case2"]
    altitude_m: float = Field(gt=0)
    waypoints: list[WaypointIn] = Field(default_factory=list)
    formation: dict[str, Any] | None = None
    end: Literal["hold", "land"] = "hold"


class ReplayIn(BaseModel):
    name: str
    speed: float = Field(gt=0)
    shadow: bool = False


# as service/mission/machine.py lists them ("set" = PUT /api/mission accepted)
ALLOWED: dict[str, list[str]] = {
    "idle": ["start", "set"],
    "flying": ["pause", "abort", "land"],
    "paused": ["resume", "abort", "land"],
    "completed": ["start", "set"],
    "aborted": ["start", "set"],
    "holding": ["start", "abort", "land", "set"],
}


@dataclass
class FakeService:
    """A fleet whose positions are a closed-form function of mission time (so replay can seek)."""

    count: int = 4
    tick_hz: float = 10.0
    token: str | None = None
    horizon: int = 20
    spacing: float = 3.0
    state: str = "idle"
    t_mission: float = 0.0
    armed: bool = False
    obstacles: dict[str, dict[str, Any]] = field(default_factory=dict)
    waypoints: list[list[float]] = field(
        default_factory=lambda: [[0, 0, -5], [40, 0, -5], [40, 30, -5]]
    )
    speed: float = 2.0
    altitude: float = 5.0
    controller: dict[str, Any] = field(default_factory=dict)
    replay: dict[str, Any] = field(
        default_factory=lambda: {
            "active": False,
            "name": None,
            "speed": 1.0,
            "position_s": 0.0,
            "duration_s": 60.0,
            "paused": False,
        }
    )
    events: list[dict[str, Any]] = field(default_factory=list)
    latest: dict[str, Any] = field(default_factory=dict)
    ticked: asyncio.Event = field(default_factory=asyncio.Event)
    ticks: int = 0
    next_obstacle: int = 1

    def __post_init__(self) -> None:
        self.controller = {
            "formation": "virtual",
            "avoidance": "polyhedral",
            "horizon": self.horizon,
            "control_horizon": 10,
            "dt": 1.0 / self.tick_hz,
            "tick_hz": self.tick_hz,
            "weights": {"q_pos": 1.0, "q_vel": 0.2, "r": 0.1, "terminal": "lqr"},
            "limits": {"a_max": 4.0, "v_max": 5.0, "jerk_max": 30.0},
            "avoidance_params": {
                "r_drone": 0.3,
                "margin": 0.2,
                "l_danger": 4.0,
                "l_allowed": 1.0,
                "penalty_weight": 50.0,
                "barrier_weight": 1.0,
                "sensing_range": 15.0,
            },
            "methods": ["explicit", "penalty-linear", "log-barrier", "polyhedral"],
        }
        for i, (c, r, v) in enumerate(
            [((20.0, 1.0), 2.0, (0.0, 0.0)), ((40.0, 15.0), 1.5, (0.0, -0.4))]
        ):
            oid = f"s{i + 1}"
            self.obstacles[oid] = {
                "id": oid,
                "kind": "cylinder",
                "center": list(c),
                "radius": r,
                "velocity": list(v),
                "z_min": None,
                "z_max": None,
                "source": "scenario",
            }
        self.obstacles["s3"] = {
            "id": "s3",
            "kind": "prism",
            "vertices": [[28, -8], [32, -8], [31, -4], [27, -5]],
            "velocity": [0.0, 0.0],
            "z_min": None,
            "z_max": None,
            "source": "scenario",
        }

    # geometry of the fake fleet
    def path_length(self) -> float:
        return sum(
            math.dist(a[:2], b[:2])
            for a, b in zip(self.waypoints, self.waypoints[1:], strict=False)
        )

    def reference(self, t: float) -> tuple[list[float], list[float]]:
        s = max(0.0, t) * self.speed
        for a, b in zip(self.waypoints, self.waypoints[1:], strict=False):
            seg = math.dist(a[:2], b[:2])
            if s <= seg and seg > 0:
                u = s / seg
                pos = [a[k] + (b[k] - a[k]) * u for k in range(3)]
                vel = [(b[k] - a[k]) / seg * self.speed for k in range(3)]
                return pos, vel
            s -= seg
        return list(map(float, self.waypoints[-1])), [0.0, 0.0, 0.0]

    @functools.cached_property
    def formation_offsets(self) -> list[tuple[float, float]]:
        return self.offsets()

    def offsets(self) -> list[tuple[float, float]]:
        side = max(1, math.ceil(math.sqrt(self.count)))
        return [
            (
                (i // side - (side - 1) / 2) * self.spacing,
                (i % side - (side - 1) / 2) * self.spacing,
            )
            for i in range(self.count)
        ]

    def drone(self, i: int, t: float, flying: bool) -> tuple[list[float], list[float]]:
        if not flying:
            return [0.0, i * 5.0, 0.0], [0.0, 0.0, 0.0]
        (rp, rv) = self.reference(t)
        ox, oy = self.formation_offsets[i]
        w = 0.4 * math.sin(0.7 * t + i)
        # the first seconds blend from the home spot into the formation (a take-off, roughly)
        u = min(1.0, t / 4.0)
        home = (0.0, i * 5.0, 0.0)
        target = (rp[0] + ox + w, rp[1] + oy, rp[2])
        pos = [h + (g - h) * u for h, g in zip(home, target, strict=True)]
        vel = [rv[0] + 0.28 * math.cos(0.7 * t + i), rv[1], 0.0]
        return pos, vel

    def frame(self) -> dict[str, Any]:
        replaying = self.replay["active"]
        t = self.replay["position_s"] if replaying else self.t_mission
        flying = replaying or self.state in ("flying", "paused", "completed", "holding")
        dt = 1.0 / self.tick_hz
        vehicles, plans, norms = [], {}, {}
        positions = []
        for i in range(self.count):
            p, v = self.drone(i, t, flying)
            positions.append(p)
            a = [-0.4 * 0.7 * math.cos(0.7 * t + i) * 0.7, 0.0, 0.0] if flying else [0.0, 0.0, 0.0]
            vehicles.append(
                {
                    "id": i + 1,
                    "position": p,
                    "velocity": v,
                    "armed": self.armed or flying,
                    "mode": "OFFBOARD" if flying else "HOLD",
                    "lost": False,
                    "input": a,
                }
            )
            if flying:
                plans[str(i + 1)] = [
                    self.drone(i, t + k * dt, True)[0] for k in range(1, self.horizon + 1)
                ]
            norms[str(i + 1)] = math.hypot(*a)
        obstacles = []
        for o in self.obstacles.values():
            moved = dict(o)
            vx, vy = o["velocity"]
            if o["kind"] == "cylinder":
                moved["center"] = [o["center"][0] + vx * t, o["center"][1] + vy * t]
            else:
                moved["vertices"] = [[x + vx * t, y + vy * t] for x, y in o["vertices"]]
            obstacles.append(moved)
        ap = self.controller["avoidance_params"]
        sep_limit = 2 * ap["r_drone"] + ap["margin"]
        min_sep = min(
            (math.dist(a, b) for k, a in enumerate(positions) for b in positions[k + 1 :]),
            default=None,
        )
        warnings = []
        for k, a in enumerate(positions):
            for j in range(k + 1, len(positions)):
                d = math.dist(a, positions[j])
                if d < sep_limit:
                    warnings.append({"kind": "separation", "ids": [k + 1, j + 1], "distance_m": d})
        min_clr = None
        for k, p in enumerate(positions):
            for o in obstacles:
                if o["kind"] != "cylinder":
                    continue
                d = math.dist(p[:2], o["center"]) - o["radius"]
                min_clr = d if min_clr is None else min(min_clr, d)
                if flying and d < ap["r_drone"] + ap["margin"]:
                    warnings.append({"kind": "clearance", "ids": [k + 1, o["id"]], "distance_m": d})
        rp, rv = self.reference(t)
        ref = {"position": rp, "velocity": rv}
        if self.ticks % 50 == 0:
            ref["path"] = self.waypoints
        return {
            "type": "state",
            "t": t,
            "tick": self.ticks,
            "vehicles": vehicles,
            "reference": ref,
            "waypoints": self.waypoints,
            "plans": plans,
            "obstacles": obstacles,
            "sensing_range_m": ap["sensing_range"],
            "mission": {"state": self.state, "progress": self.progress()},
            "metrics": {
                "solve_ms": 4.0 + 2.0 * math.sin(t) + self.count * 0.2,
                "min_separation_m": min_sep,
                "min_clearance_m": min_clr,
                "formation_error_m": abs(0.4 * math.sin(0.7 * t)),
                "deadline_ms": 1000.0 / self.tick_hz,
                "input_norms": norms,
            },
            "warnings": warnings,
            "replay": dict(self.replay) if replaying else None,
        }

    def progress(self) -> float:
        length = self.path_length()
        return 0.0 if length <= 0 else min(1.0, self.t_mission * self.speed / length)

    def mission_body(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "mission": {
                "type": "waypoints",
                "altitude_m": self.altitude,
                "waypoints": [{"position": p, "speed": self.speed} for p in self.waypoints],
                "formation": {"offsets": None, "spacing_m": self.spacing},
                "end": "hold",
            },
            "progress": self.progress(),
            "elapsed_s": self.t_mission,
            "message": "",
            "allowed": ALLOWED.get(self.state, []),
        }

    def event(
        self, kind: str, message: str, level: str = "info", vehicle: int | None = None
    ) -> None:
        self.events.append(
            {
                "type": "event",
                "t": self.t_mission,
                "kind": kind,
                "vehicle": vehicle,
                "message": message,
                "level": level,
            }
        )

    def step(self) -> None:
        self.ticks += 1
        dt = 1.0 / self.tick_hz
        if self.state == "flying":
            self.t_mission += dt
            if self.progress() >= 1.0:
                self.state = "completed"
                self.event("mission_state", "mission completed")
        r = self.replay
        if r["active"] and not r["paused"]:
            r["position_s"] = min(r["duration_s"], r["position_s"] + dt * r["speed"])


def fake_app(service: FakeService) -> FastAPI:
    """FastAPI app for `service`: docs/api.md endpoints, /ws, and web/ at /."""

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        async def tick() -> None:
            # a fixed schedule (not sleep-after-work), one frame computed per tick for all clients
            loop = asyncio.get_running_loop()
            period = 1.0 / service.tick_hz
            next_at = loop.time()
            while True:
                service.step()
                service.latest = service.frame()
                done, service.ticked = service.ticked, asyncio.Event()
                done.set()
                next_at += period
                await asyncio.sleep(max(0.0, next_at - loop.time()))

        service.ticked = asyncio.Event()
        task = asyncio.get_running_loop().create_task(tick())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    app = FastAPI(lifespan=lifespan)

    def check_token(request: Request) -> None:
        if service.token is None:
            return
        if request.headers.get("authorization", "") != f"Bearer {service.token}":
            raise HTTPException(
                401, "a valid token is required", headers={"WWW-Authenticate": "Bearer"}
            )

    @app.get("/api/auth")
    def get_auth() -> dict[str, bool]:
        return {"required": service.token is not None}

    @app.get("/api/fleet")
    def get_fleet() -> dict[str, Any]:
        frame = service.frame()
        return {
            "origin": [47.397742, 8.545594, 488.0],
            "vehicles": [
                {
                    "id": v["id"],
                    "autopilot": "px4",
                    "mode": v["mode"],
                    "armed": v["armed"],
                    "landed_state": "in_air",
                    "position": v["position"],
                    "velocity": v["velocity"],
                    "battery": {"voltage": 16.2, "remaining": 87},
                    "link": {
                        "name": f"udpin://127.0.0.1:{14540 + v['id']}",
                        "lost": False,
                        "heartbeat_age_s": 0.4,
                        "setpoint_rate_hz": 10.0,
                        "packets_in": 100,
                        "packets_out": 50,
                        "drops": 0,
                        "command_rtt_ms": 12.0,
                    },
                }
                for v in frame["vehicles"]
            ],
        }

    @app.post("/api/fleet/{command}")
    def fleet_command(
        command: str, request: Request, body: Annotated[dict[str, Any] | None, Body()] = None
    ) -> Any:
        check_token(request)
        if command not in ("arm", "disarm", "takeoff", "land", "hold"):
            raise HTTPException(404, f"unknown fleet command {command!r}")
        service.armed = command in ("arm", "takeoff")
        return {
            "outcomes": [
                {"id": i + 1, "command": command, "ok": True, "detail": ""}
                for i in range(service.count)
            ]
        }

    @app.get("/api/mission")
    def get_mission() -> dict[str, Any]:
        return service.mission_body()

    @app.put("/api/mission")
    def put_mission(mission: MissionIn, request: Request) -> dict[str, Any]:
        check_token(request)
        if service.state not in ("idle", "completed", "aborted", "holding"):
            raise HTTPException(409, f"the mission cannot be changed while {service.state}")
        if mission.type == "waypoints":
            if len(mission.waypoints) < 2:
                raise HTTPException(
                    422,
                    [
                        {
                            "loc": ["body", "waypoints"],
                            "msg": "at least 2 waypoints",
                            "type": "value_error",
                        }
                    ],
                )
            service.waypoints = [w.position for w in mission.waypoints]
            service.speed = mission.waypoints[-1].speed
        service.altitude = mission.altitude_m
        service.state, service.t_mission = "idle", 0.0
        return service.mission_body()

    @app.post("/api/mission/{command}")
    def mission_command(command: str, request: Request) -> dict[str, Any]:
        check_token(request)
        if command not in ("start", "pause", "resume", "abort", "land"):
            raise HTTPException(404, f"unknown mission command {command!r}")
        if command not in ALLOWED.get(service.state, []):
            raise HTTPException(409, f"cannot {command} while {service.state}")
        new = {
            "start": "flying",
            "pause": "paused",
            "resume": "flying",
            "abort": "aborted",
            "land": "completed",
        }
        if command == "start":
            service.t_mission = 0.0
        service.state = new[command]
        service.event("mission_state", f"mission {service.state}")
        return service.mission_body()

    @app.get("/api/obstacles")
    def list_obstacles() -> dict[str, Any]:
        return {"obstacles": list(service.obstacles.values())}

    def stored(oid: str) -> dict[str, Any]:
        if oid not in service.obstacles:
            raise HTTPException(404, f"no obstacle {oid!r}")
        return service.obstacles[oid]

    def normalised(body: CylinderIn, oid: str, source: str) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": oid,
            "kind": body.kind,
            "velocity": body.velocity,
            "z_min": body.z_min,
            "z_max": body.z_max,
            "source": source,
        }
        if body.kind == "cylinder":
            out |= {"center": body.center, "radius": body.radius}
        else:
            out["vertices"] = body.vertices
        return out

    @app.post("/api/obstacles", status_code=201)
    def add_obstacle(body: CylinderIn, request: Request) -> dict[str, Any]:
        check_token(request)
        oid = f"api-{service.next_obstacle}"
        service.next_obstacle += 1
        service.obstacles[oid] = normalised(body, oid, "api")
        return service.obstacles[oid]

    @app.get("/api/obstacles/{oid}")
    def get_obstacle(oid: str) -> dict[str, Any]:
        return stored(oid)

    @app.put("/api/obstacles/{oid}")
    def put_obstacle(oid: str, body: CylinderIn, request: Request) -> dict[str, Any]:
        check_token(request)
        old = stored(oid)
        service.obstacles[oid] = normalised(body, oid, old["source"])
        return service.obstacles[oid]

    @app.delete("/api/obstacles/{oid}")
    def delete_obstacle(oid: str, request: Request) -> dict[str, Any]:
        check_token(request)
        stored(oid)
        return {"deleted": service.obstacles.pop(oid)["id"]}

    @app.get("/api/controller")
    def get_controller() -> dict[str, Any]:
        return service.controller

    @app.put("/api/controller")
    def put_controller(body: ControllerIn, request: Request) -> Any:
        check_token(request)
        c = service.controller
        horizon = body.horizon if body.horizon is not None else c["horizon"]
        control = body.control_horizon if body.control_horizon is not None else c["control_horizon"]
        if control > horizon:
            return JSONResponse(
                status_code=422,
                content={
                    "detail": [
                        {
                            "loc": ["body", "horizon"],
                            "msg": "Value error, must be ≥ control horizon",
                            "type": "value_error",
                        }
                    ]
                },
            )
        for key, value in body.model_dump(exclude_none=True).items():
            if isinstance(value, dict):
                c[key] = {**c[key], **value}
            else:
                c[key] = value
        return c

    @app.get("/api/metrics")
    def get_metrics() -> dict[str, Any]:
        ap = service.controller["avoidance_params"]
        return {
            "ticks": service.ticks,
            "tick_hz": service.tick_hz,
            "safety": {
                "separation_m": 2 * ap["r_drone"] + ap["margin"],
                "clearance_m": ap["r_drone"] + ap["margin"],
            },
        }

    @app.get("/api/recordings")
    def recordings() -> dict[str, Any]:
        return {
            "recordings": [
                {
                    "name": "fake-flight.tlog",
                    "size_bytes": 204800,
                    "created": "2026-12-13T09:00:00Z",
                    "events": "fake-flight.events.jsonl",
                    "duration_s": 60.0,
                }
            ]
        }

    @app.post("/api/replay")
    def start_replay(body: ReplayIn, request: Request) -> dict[str, Any]:
        check_token(request)
        if service.state in ("flying", "paused"):
            raise HTTPException(409, "cannot replay while a mission is flying")
        if body.name != "fake-flight.tlog":
            raise HTTPException(404, f"no recording {body.name!r}")
        service.replay.update(
            active=True, name=body.name, speed=body.speed, position_s=0.0, paused=False
        )
        service.event("replay", f"replay of {body.name} started")
        return service.replay

    @app.get("/api/replay")
    def get_replay() -> dict[str, Any]:
        return service.replay

    @app.put("/api/replay")
    def replay_speed(request: Request, body: Annotated[dict[str, float], Body()]) -> dict[str, Any]:
        check_token(request)
        service.replay["speed"] = float(body["speed"])
        return service.replay

    @app.post("/api/replay/seek")
    def replay_seek(request: Request, body: Annotated[dict[str, float], Body()]) -> dict[str, Any]:
        check_token(request)
        service.replay["position_s"] = max(
            0.0, min(service.replay["duration_s"], float(body["position_s"]))
        )
        return service.replay

    @app.post("/api/replay/{verb}")
    def replay_verb(verb: str, request: Request) -> dict[str, Any]:
        check_token(request)
        if not service.replay["active"]:
            raise HTTPException(409, "no replay is running")
        if verb in ("pause", "resume"):
            service.replay["paused"] = verb == "pause"
        elif verb == "stop":
            service.replay["active"] = False
        else:
            raise HTTPException(404, f"unknown replay command {verb!r}")
        return service.replay

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        if service.token is not None and websocket.query_params.get("token") != service.token:
            await websocket.close(code=1008)
            return
        await websocket.accept()
        sent_events = len(service.events)
        try:
            while True:
                await service.ticked.wait()
                await websocket.send_text(json.dumps(service.latest))
                while sent_events < len(service.events):
                    await websocket.send_json(service.events[sent_events])
                    sent_events += 1
        except (WebSocketDisconnect, RuntimeError):
            return

    app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    return app


def run_fake(port: int, options: dict[str, Any]) -> None:
    """Serve FakeService(**options) on 127.0.0.1:port (blocking; run it in a subprocess)."""
    import uvicorn

    uvicorn.run(fake_app(FakeService(**options)), host="127.0.0.1", port=port, log_level="warning")


# ---- the real service with in-process stubs ------------------------------------------------


def run_harness(port: int, options: dict[str, Any]) -> None:
    """The real service (runtime, API, dashboard) on 127.0.0.1:port with its stub vehicles in
    this process, so one of them can be silenced: SIGUSR1 stops the last vehicle (its link is
    then lost, as when a drone crashes or flies out of radio range). Blocking; run it in a
    subprocess (`start_harness`). `options`: count, scenario, time_scale, record_dir."""

    async def main() -> None:
        import uvicorn

        from service.app import create_app
        from service.config import load_config
        from service.runtime import Runtime
        from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port

        count = int(options.get("count", 4))
        base = free_udp_base_port(count)
        config = load_config(None, {
            "port": port, "scenario": options.get("scenario", "case2"),
            "time_scale": float(options.get("time_scale", 3.0)), "stub": count,
            "stub_base_port": base, "record_dir": options.get("record_dir"),
        })  # fmt: skip
        links = tuple(f"udpin://127.0.0.1:{base + i}" for i in range(count))
        runtime = Runtime(config, links=links)
        fleet = StubFleet(count, StubConfig(time_scale=config.time_scale), base_port=base)
        loop = asyncio.get_running_loop()
        silenced = asyncio.Event()
        loop.add_signal_handler(signal.SIGUSR1, silenced.set)
        server = uvicorn.Server(uvicorn.Config(create_app(runtime.station), host="127.0.0.1", port=port,
                                               log_level="warning", lifespan="off"))
        loop.add_signal_handler(signal.SIGTERM, lambda: setattr(server, "should_exit", True))

        async def silence() -> None:
            await silenced.wait()
            await fleet.stop_vehicle(count - 1)

        await runtime.start()
        try:
            await fleet.start()
            watcher = asyncio.create_task(silence())
            try:
                await server.serve()
            finally:
                watcher.cancel()
        finally:
            try:
                await runtime.stop()
            finally:
                await fleet.stop()

    asyncio.run(main())


# ---- processes ------------------------------------------------------------------------------


@dataclass
class Served:
    """A running service (real or fake) in a subprocess."""

    proc: subprocess.Popen[bytes]
    base_url: str
    log_path: Path

    def log_tail(self, n: int = 4000) -> str:
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")[-n:]
        return ""


def _wait_http(served: Served, check: str, timeout_s: float, ready: Any = None) -> None:
    deadline = time.monotonic() + timeout_s
    last = ""
    while time.monotonic() < deadline:
        if served.proc.poll() is not None:
            raise RuntimeError(
                f"service exited with {served.proc.returncode}:\n{served.log_tail()}"
            )
        try:
            r = httpx.get(served.base_url + check, timeout=2.0)
            if r.status_code == 200 and (ready is None or ready(r.json())):
                return
            last = f"HTTP {r.status_code}: {r.text[:200]}"
        except httpx.HTTPError as exc:
            last = repr(exc)
        time.sleep(0.25)
    stop(served)
    raise RuntimeError(f"service not ready after {timeout_s} s ({last}):\n{served.log_tail()}")


def _spawn(cmd: list[str], port: int, log_dir: Path, name: str) -> Served:
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}-{port}.log"
    log = log_path.open("wb")
    env = {**os.environ, "MAVLINK20": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd, stdout=log, stderr=subprocess.STDOUT, cwd=log_dir, env=env, start_new_session=True
    )
    log.close()
    return Served(proc, f"http://127.0.0.1:{port}", log_path)


def start_fake(log_dir: Path, **options: Any) -> Served:
    """The fake service in a subprocess; `options` are FakeService fields (count, token, ...)."""
    port = free_port()
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import web_support; "
        f"web_support.run_fake({port}, {options!r})"
    )
    served = _spawn([sys.executable, "-c", code], port, log_dir, "fake")
    _wait_http(served, "/api/auth", 20.0)
    return served


def start_harness(log_dir: Path, **options: Any) -> Served:
    """`run_harness` in a subprocess; returns once /api/fleet lists every stub with a position.
    `silence_last_vehicle(served)` then cuts the last one off."""
    port = free_port()
    count = int(options.get("count", 4))
    options = {**options, "record_dir": str(options.get("record_dir") or log_dir / "recordings")}
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import web_support; "
        f"web_support.run_harness({port}, {options!r})"
    )
    served = _spawn([sys.executable, "-c", code], port, log_dir, "harness")

    def ready(body: dict[str, Any]) -> bool:
        return len([v for v in body.get("vehicles", []) if v.get("position")]) >= count

    _wait_http(served, "/api/fleet", 90.0, ready=ready)
    return served


def silence_last_vehicle(served: Served) -> None:
    """The harness's last stub vehicle goes silent (see `run_harness`)."""
    os.kill(served.proc.pid, signal.SIGUSR1)


def serve_command() -> list[str]:
    """The command line that runs `formation-gcs serve` here.

    The console script when it has the sub-command; else `python -m service.serve_cli serve`
    (the same code, before service/cli.py lists it). Raises RuntimeError saying why neither works.
    """
    candidates = []
    exe = Path(sys.executable).with_name("formation-gcs")
    if exe.exists():
        candidates.append([str(exe), "serve"])
    candidates.append([sys.executable, "-m", "service.serve_cli", "serve"])
    why = []
    for cmd in candidates:
        try:
            out = subprocess.run([*cmd, "--help"], capture_output=True, timeout=60, text=True)
        except (OSError, subprocess.TimeoutExpired) as exc:
            why.append(f"{' '.join(cmd)}: {exc}")
            continue
        if out.returncode == 0 and "--stub" in out.stdout:
            return cmd
        why.append(f"{' '.join(cmd)}: {(out.stdout + out.stderr).strip()[-200:]}")
    raise RuntimeError("no way to run formation-gcs serve: " + "; ".join(why))


def service_has_serve() -> str | None:
    """None if the service can be started, else why not."""
    try:
        serve_command()
    except RuntimeError as exc:
        return str(exc)
    return None


def start_service(
    log_dir: Path,
    stubs: int = 4,
    scenario: str = "case2",
    time_scale: float = 3.0,
    extra: list[str] | None = None,
    timeout_s: float = 90.0,
    record_dir: Path | None = None,
) -> Served:
    """`formation-gcs serve --stub N` on free ports; returns once /api/fleet lists N positions.

    Stub UDP ports and the recording directory (default <log_dir>/recordings) are private to
    this run, so parallel runs (and other engineers' tests) do not collide.
    """
    from sim_sitl_stub import free_udp_base_port

    cmd = serve_command()
    port = free_port()
    record_dir = record_dir or log_dir / "recordings"
    record_dir.mkdir(parents=True, exist_ok=True)
    args = [
        *cmd, "--stub", str(stubs), "--scenario", scenario, "--port", str(port),
        "--time-scale", str(time_scale), "--stub-base-port", str(free_udp_base_port(stubs)),
        "--record-dir", str(record_dir), *(extra or []),
    ]  # fmt: skip
    served = _spawn(args, port, log_dir, "service")

    def ready(body: dict[str, Any]) -> bool:
        return len([v for v in body.get("vehicles", []) if v.get("position")]) >= stubs

    _wait_http(served, "/api/fleet", timeout_s, ready=ready)
    return served


def stop(served: Served, timeout_s: float = 10.0) -> None:
    """SIGTERM the service's process group, then SIGKILL if it lingers."""
    if served.proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(served.proc.pid, signal.SIGTERM)
        try:
            served.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(served.proc.pid, signal.SIGKILL)
            served.proc.wait(timeout=5)


@contextlib.contextmanager
def chromium_browser() -> Iterator[Any]:
    """Headless Debian Chromium through Playwright (no browser download)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield browser
        finally:
            browser.close()


def new_token() -> str:
    return secrets.token_urlsafe(16)
