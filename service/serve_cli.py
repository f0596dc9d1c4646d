"""``formation-gcs serve`` and ``formation-gcs replay``: sub-commands added to service.cli.

service/cli.py adds them with::

    from service.serve_cli import add_replay_parser, add_serve_parser
    add_serve_parser(subparsers); add_replay_parser(subparsers)

Each parser sets ``func`` (argparse.Namespace -> exit code). ``python -m service.serve_cli``
runs the two on their own.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import signal
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.config import ServiceConfig, ServiceConfigError, load_config

if TYPE_CHECKING:
    from service.scenario import Scenario

log = logging.getLogger("formation_gcs")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; any other "
                   "address requires a bearer token for control endpoints)")
    p.add_argument("--port", type=int, default=None, help="HTTP port (default 8000)")
    p.add_argument("--token", default=None, help="bearer token (default: generated and printed "
                   "when bound off loopback)")
    p.add_argument("--tick-hz", type=float, default=None, dest="tick_hz",
                   help="control tick rate (default 10)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with the same keys")
    p.add_argument("--log-level", default="info", dest="log_level", type=str.lower,
                   choices=("debug", "info", "warning", "error"),
                   help="console log level (default info: state changes, fallbacks, link "
                   "events and a status line every 10 s)")


def add_serve_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("serve", help="run the ground station: vehicles, controller, API",
                              description="Fly a fleet in formation: MAVLink bridge, 10 Hz MPC "
                              "control tick, REST/WebSocket API and dashboard in one process.")
    _common(p)
    p.add_argument("--stub", type=int, default=None, metavar="N",
                   help="start N stub vehicles (python -m sim_sitl_stub, PX4 SITL ports)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot", "mixed"), default=None,
                   help="stub personality (default px4; mixed alternates)")
    p.add_argument("--connect", action="append", default=None, metavar="URL", dest="links",
                   help="vehicle link, repeatable: udpin://0.0.0.0:14540, tcp://127.0.0.1:5760")
    p.add_argument("--scenario", default=None, help="scenario name (case1, case2, ...) or file")
    p.add_argument("--mission", type=Path, default=None, metavar="FILE.plan",
                   help="QGroundControl .plan: its waypoint items become the formation's path "
                   "(converted to the fleet frame once the fleet origin is known)")
    p.add_argument("--time-scale", type=float, default=None, dest="time_scale",
                   help="run stubs and control loop this many times faster than real time")
    p.add_argument("--record-dir", type=Path, default=None, dest="record_dir",
                   help="where .tlog and .events.jsonl go (default ./recordings)")
    p.add_argument("--avoidance", default=None,
                   help="explicit | penalty-linear | log-barrier | polyhedral")
    p.add_argument("--formation", choices=("virtual", "consensus"), default=None)
    p.add_argument("--controller", choices=("centralized", "distributed"), default=None,
                   help="one fleet MPC (default) or one QP per vehicle (docs/distributed.md)")
    p.add_argument("--engine", choices=("local", "process", "ray"), default=None,
                   help="distributed only: where the vehicle QPs run (default local)")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="distributed --engine process|ray: workers (default 2)")
    p.add_argument("--ray-address", default=None, dest="ray_address", metavar="A",
                   help="--engine ray: the Ray cluster to join (default: a local Ray instance)")
    p.add_argument("--stub-base-port", type=int, default=None, dest="stub_base_port")
    p.add_argument("--no-vehicle-model", action="store_const", const=False, default=None,
                   dest="vehicle_model", help="send the planned accelerations unchanged instead "
                   "of inverting each vehicle's identified gain and drag")
    p.add_argument("--no-delay-compensation", action="store_false", default=None,
                   dest="delay_compensation",
                   help="plan from the fixes as received, not predicted over the link delay")
    p.add_argument("--no-state-estimation", action="store_false", default=None,
                   dest="state_estimation",
                   help="plan from the velocity the autopilots report instead of one estimated "
                        "from how their positions move")
    p.add_argument("--reengage", action=argparse.BooleanOptionalAction, default=None,
                   help="re-engage a vehicle that left OFFBOARD/GUIDED or its link once it is "
                        "back (default: yes; config key reengage)")
    p.add_argument("--vehicles", default=None, metavar="IDS",
                   help="pin the fleet the mission flies, e.g. 1,2,3,4; other vehicles are "
                   "reported as foreign and never flown")
    p.add_argument("--signing-key-file", type=Path, default=None, dest="signing_key_file",
                   metavar="FILE", help="MAVLink 2 signing key (32 bytes, PX4's 40-byte "
                   "mavlink-signing-key.bin, or 64 hex digits): unsigned or wrongly signed "
                   "frames are rejected (docs/service.md)")
    p.set_defaults(func=serve_main)
    return p


def add_replay_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("replay", help="replay a .tlog through the API and dashboard",
                              description="Feed a recorded .tlog through the bridge (no "
                              "setpoints sent); optionally recompute the controller in shadow.")
    p.add_argument("file", type=Path, help="the .tlog (its .events.jsonl beside it is used too)")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--shadow", action="store_true",
                   help="compute what the controller would have sent (shown, never sent)")
    _common(p)
    p.set_defaults(func=replay_main)
    return p


_SERVE_KEYS = ("host", "port", "token", "tick_hz", "stub", "autopilot", "links", "scenario",
               "time_scale", "record_dir", "avoidance", "formation", "stub_base_port", "mission",
               "vehicle_model", "delay_compensation", "state_estimation", "vehicles",
               "signing_key_file", "controller", "engine", "workers", "ray_address")
_MISSION_KEYS = ("reengage",)


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    overrides = {k: getattr(args, k) for k in (*_SERVE_KEYS, *_MISSION_KEYS) if hasattr(args, k)}
    if overrides.get("links"):
        overrides["links"] = tuple(overrides["links"])
    return load_config(getattr(args, "config", None), overrides)


def stub_links(config: ServiceConfig) -> tuple[str, ...]:
    return tuple(f"udpin://127.0.0.1:{config.stub_base_port + i}" for i in range(config.stub))


#: Stub vehicles per stub process: a larger --stub is split over several processes (one
#: asyncio loop flying 64+ vehicles answers commands late on a loaded machine).
STUBS_PER_PROCESS = 32


async def start_stub_process(config: ServiceConfig,
                             signing_key: bytes | None = None) -> asyncio.subprocess.Process:
    return (await start_stub_processes(config, signing_key))[0]


def with_stub_origin(config: ServiceConfig) -> ServiceConfig:
    """``config`` with the fleet origin at the stubs' first home when it names none. Without
    one the fleet frame is anchored at whichever vehicle's first fix arrives first: with 64
    stubs that was vehicle 1 in one run and vehicle 33 (160 m east) in the next, and the
    scenario's obstacles, given in the fleet frame, moved 160 m relative to the vehicles."""
    if not config.stub or config.origin is not None:
        return config
    from sim_sitl_stub.config import StubConfig

    return dataclasses.replace(config, origin=StubConfig().home)


async def start_stub_processes(config: ServiceConfig, signing_key: bytes | None = None
                               ) -> list[asyncio.subprocess.Process]:
    """``config.stub`` vehicles in shares of STUBS_PER_PROCESS, vehicle i on base port + i."""
    extra = ("--signing-key", signing_key.hex()) if signing_key is not None else ()
    procs = []
    for first in range(0, config.stub, STUBS_PER_PROCESS):
        count = min(STUBS_PER_PROCESS, config.stub - first)
        procs.append(await asyncio.create_subprocess_exec(
            sys.executable, "-m", "sim_sitl_stub", "--count", str(count),
            # (shares of an even size keep "mixed"'s fleet-wide px4, ardupilot alternation)
            "--first-sysid", str(first + 1), "--autopilot", config.autopilot,
            "--base-port", str(config.stub_base_port + first),
            "--time-scale", repr(config.time_scale), *extra, stdout=asyncio.subprocess.DEVNULL))
    return procs


async def stop_process(proc: asyncio.subprocess.Process | None) -> None:
    if proc is None or proc.returncode is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        proc.terminate()
    try:
        await asyncio.wait_for(proc.wait(), 5.0)
    except TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            proc.kill()
        await proc.wait()


def startup_errors() -> tuple[type[Exception], ...]:
    """Errors that mean the command line or a file named on it is wrong: one line, exit 2."""
    from mavlink_bridge.errors import LinkError, LinkURLError
    from service.mpc.errors import MPCError
    from service.scenario import ScenarioError

    # LinkError: a vehicle link that cannot be opened (UDP port in use, no such serial device).
    return (ServiceConfigError, ScenarioError, LinkURLError, LinkError, MPCError)


def check_serve_config(config: ServiceConfig) -> Scenario | None:
    """What would otherwise fail half-way through start-up, checked before anything starts:
    the avoidance method, the scenario (name, keys, values), the link URLs. Returns the parsed
    scenario (None without one), which the Runtime is given: the file is read once, here."""
    from mavlink_bridge.url import parse_link_url
    from service.mpc import AVOIDANCE_METHODS
    from service.scenario import ScenarioError, scenario_names
    from service.startup import configured_scenario

    if config.avoidance is not None and config.avoidance not in AVOIDANCE_METHODS:
        raise ServiceConfigError("avoidance", config.avoidance, "unknown avoidance method",
                                 message=f"unknown avoidance method {config.avoidance!r} "
                                 f"(known: {', '.join(AVOIDANCE_METHODS)})")
    try:
        scenario = configured_scenario(config)
    except ScenarioError as err:
        if err.key == "name":
            raise ServiceConfigError("scenario", config.scenario, "unknown scenario",
                                     message=f"unknown scenario {config.scenario!r} (known: "
                                     f"{', '.join(scenario_names())})") from None
        raise
    for url in config.links:
        parse_link_url(url)
    return scenario


def bind_http(host: str, port: int) -> socket.socket:
    """The API's listening socket, bound before anything is announced or started (uvicorn is
    handed this socket, so a port in use is reported as a usage error, not after start-up)."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    except socket.gaierror as exc:
        raise ServiceConfigError("host", host, f"cannot be resolved ({exc.strerror})") from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        why = exc.strerror or str(exc)
        raise ServiceConfigError("port", port, why, message=f"cannot listen on {host}:{port}: "
                                 f"{why.lower()} (choose another --port)") from None
    return sock


def configure_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _usage_error(command: str, exc: Exception) -> int:
    print(f"error: formation-gcs {command}: {exc}", file=sys.stderr)
    return 2


def _announce(runtime: Any, config: ServiceConfig, sock: socket.socket | None = None) -> None:
    port = sock.getsockname()[1] if sock is not None else config.port
    url = f"http://{config.host}:{port}"
    print(f"formation-gcs: API and dashboard at {url} (OpenAPI at {url}/docs)", flush=True)
    if config.auth_required:
        print(f"formation-gcs: bound off loopback: control endpoints need "
              f"'Authorization: Bearer {runtime.token}'", flush=True)
    if runtime.paths is not None:
        print(f"formation-gcs: recording to {runtime.paths.tlog}", flush=True)


async def _serve_http(runtime: Any, config: ServiceConfig,
                      sock: socket.socket | None = None) -> None:
    import uvicorn

    from service.app import create_app

    app = create_app(runtime.station)
    server = uvicorn.Server(uvicorn.Config(app, host=config.host, port=config.port,
                                           log_level="warning", lifespan="off"))
    if sock is None:
        sock = bind_http(config.host, config.port)
    _announce(runtime, config, sock)
    try:
        await server.serve(sockets=[sock])
    finally:
        sock.close()


def read_mission_plan(config: ServiceConfig) -> Any:
    """The ``--mission`` .plan, parsed before anything starts (a bad file is one line, exit 2)."""
    if config.mission is None:
        return None
    from service.mission.qgc_plan import PlanError, read_plan

    try:
        return read_plan(config.mission)
    except PlanError as exc:
        raise ServiceConfigError("mission", str(config.mission), str(exc)) from exc


async def apply_mission_plan(runtime: Any, plan: Any, poll_s: float = 0.2) -> None:
    """Set the .plan as the mission once the fleet origin is known (fixed in the config, or from
    the first vehicle's global position): lat/lon has no place in the fleet frame before that."""
    from mavlink_bridge.frames import LocalTangentPlane
    from service.errors import ServiceError
    from service.mission.qgc_plan import plan_to_spec

    origin = runtime.config.origin
    while origin is None:
        origin = getattr(runtime.bridge, "origin", None)
        if origin is None:
            await asyncio.sleep(poll_s)
    try:
        spec = plan_to_spec(plan, LocalTangentPlane.from_origin(origin))
        runtime.mission.set_mission(spec)
    except (ServiceError, ValueError) as exc:
        runtime.emit("mission_state", f"mission from {runtime.config.mission} not set: {exc}",
                     "error", None)
        return
    log.info("mission from %s: %d waypoints", runtime.config.mission, len(spec.waypoints))


async def run_serve(config: ServiceConfig, sock: socket.socket | None = None,
                    scenario: Scenario | None = None) -> None:
    """``scenario``: ``config.scenario`` parsed (check_serve_config), None without one."""
    from service.console import report_status
    from service.runtime import Runtime

    links = stub_links(config) if config.stub else config.links
    if not links:
        raise ServiceConfigError("links", (), "no vehicles: give --stub N or --connect URL")
    config = with_stub_origin(config)
    from service.control.solver import solver_factory

    plan = read_mission_plan(config)
    procs: list[asyncio.subprocess.Process] = []
    runtime = Runtime(config, scenario=scenario, links=links, solver_factory=solver_factory(
        config.controller, config.engine, config.workers, config.ray_address))
    if sock is None:
        sock = bind_http(config.host, config.port)
    try:
        await runtime.start()
        if plan is not None:
            runtime.spawn(apply_mission_plan(runtime, plan), "mission-plan")
        runtime.spawn(report_status(runtime), "console-status")
        if config.stub:
            procs = await start_stub_processes(config, runtime.signing_key)
        await _serve_http(runtime, config, sock)
    finally:
        try:
            await runtime.stop()
        finally:
            sock.close()
            for proc in procs:
                await stop_process(proc)


async def run_replay(config: ServiceConfig, path: Path, speed: float, shadow: bool,
                     sock: socket.socket | None = None, scenario: Scenario | None = None) -> None:
    from mavlink_bridge import TlogError
    from mavlink_bridge.tlog import check_tlog
    from service.replay import ReplayController, replay_url
    from service.runtime import Runtime

    if not await asyncio.to_thread(path.is_file):
        raise ServiceConfigError("file", str(path), "no such recording")
    try:
        await asyncio.to_thread(check_tlog, path)
    except TlogError as exc:
        raise ServiceConfigError("file", str(path), str(exc)) from None
    runtime = Runtime(config, scenario=scenario, links=(replay_url(path, speed),), shadow=True,
                      record=False, expected_vehicles=0)
    if sock is None:
        sock = bind_http(config.host, config.port)
    try:
        await runtime.start()
        ctl = ReplayController(path, speed, shadow, runtime.bridge, owns_bridge=False)
        await ctl.prepare()
        runtime.playback.attach(ctl)
        runtime.spawn(_report_end(ctl), "replay-end")
        await _serve_http(runtime, config, sock)
    finally:
        try:
            await runtime.stop()
        finally:
            sock.close()


async def _report_end(ctl: Any) -> None:
    player = ctl.bridge.replay
    if player is not None:
        await player.finished.wait()
        log.info("replay of %s: end of the recording reached (seek to play it again)", ctl.name)


def _terminate_as_interrupt() -> Any:
    """SIGTERM stops the service like Ctrl-C: the vehicles' stub process and the recording are
    closed in ``finally``. (uvicorn re-raises the signal it captured after its shutdown; with
    the default handler the process would die there, orphaning the stub process.)"""
    def handler(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def serve_main(args: argparse.Namespace) -> int:
    errors = startup_errors()
    try:
        config = config_from_args(args)
        scenario = check_serve_config(config)
        sock = bind_http(config.host, config.port)
    except errors as exc:
        return _usage_error("serve", exc)
    configure_logging(getattr(args, "log_level", "info"))
    previous = _terminate_as_interrupt()
    try:
        asyncio.run(run_serve(config, sock, scenario))
    except errors as exc:
        return _usage_error("serve", exc)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        signal.signal(signal.SIGTERM, previous)
    return 0


def replay_main(args: argparse.Namespace) -> int:
    from service.startup import configured_scenario

    try:
        config = config_from_args(args)
        config = dataclasses.replace(config, record=False, time_scale=1.0)
        scenario = configured_scenario(config)     # a config file may name one: read it once
        sock = bind_http(config.host, config.port)
    except startup_errors() as exc:
        return _usage_error("replay", exc)
    configure_logging(getattr(args, "log_level", "info"))
    previous = _terminate_as_interrupt()
    try:
        asyncio.run(run_replay(config, args.file, args.speed, args.shadow, sock, scenario))
    except startup_errors() as exc:
        return _usage_error("replay", exc)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        signal.signal(signal.SIGTERM, previous)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="formation-gcs")
    sub = parser.add_subparsers(dest="command", required=True)
    add_serve_parser(sub)
    add_replay_parser(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
