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
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service.config import ServiceConfig, ServiceConfigError, load_config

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
    p.add_argument("--time-scale", type=float, default=None, dest="time_scale",
                   help="run stubs and control loop this many times faster than real time")
    p.add_argument("--record-dir", type=Path, default=None, dest="record_dir",
                   help="where .tlog and .events.jsonl go (default ./recordings)")
    p.add_argument("--avoidance", default=None,
                   help="explicit | penalty-linear | log-barrier | polyhedral")
    p.add_argument("--formation", choices=("virtual", "consensus"), default=None)
    p.add_argument("--controller", choices=("centralized", "distributed"), default=None,
                   help="one fleet MPC (default) or one QP per vehicle (docs/distributed.md)")
    p.add_argument("--stub-base-port", type=int, default=None, dest="stub_base_port")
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
               "time_scale", "record_dir", "avoidance", "formation", "stub_base_port",
               "controller")


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    overrides = {k: getattr(args, k) for k in _SERVE_KEYS if hasattr(args, k)}
    if overrides.get("links"):
        overrides["links"] = tuple(overrides["links"])
    return load_config(getattr(args, "config", None), overrides)


def stub_links(config: ServiceConfig) -> tuple[str, ...]:
    return tuple(f"udpin://127.0.0.1:{config.stub_base_port + i}" for i in range(config.stub))


async def start_stub_process(config: ServiceConfig) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_sitl_stub", "--count", str(config.stub),
        "--autopilot", config.autopilot, "--base-port", str(config.stub_base_port),
        "--time-scale", repr(config.time_scale), stdout=asyncio.subprocess.DEVNULL)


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


def _announce(runtime: Any, config: ServiceConfig) -> None:
    url = f"http://{config.host}:{config.port}"
    print(f"formation-gcs: API and dashboard at {url} (OpenAPI at {url}/docs)", flush=True)
    if config.auth_required:
        print(f"formation-gcs: bound off loopback: control endpoints need "
              f"'Authorization: Bearer {runtime.token}'", flush=True)
    if runtime.paths is not None:
        print(f"formation-gcs: recording to {runtime.paths.tlog}", flush=True)


async def _serve_http(runtime: Any, config: ServiceConfig) -> None:
    import uvicorn

    from service.app import create_app

    app = create_app(runtime)
    server = uvicorn.Server(uvicorn.Config(app, host=config.host, port=config.port,
                                           log_level="warning", lifespan="off"))
    _announce(runtime, config)
    await server.serve()


async def run_serve(config: ServiceConfig) -> None:
    from service.runtime import Runtime

    links = stub_links(config) if config.stub else config.links
    if not links:
        raise ServiceConfigError("links", (), "no vehicles: give --stub N or --connect URL")
    from service.control.solver import solver_factory

    proc = None
    runtime = Runtime(config, links=links, solver_factory=solver_factory(config.controller))
    try:
        await runtime.start()
        if config.stub:
            proc = await start_stub_process(config)
        await _serve_http(runtime, config)
    finally:
        try:
            await runtime.stop()
        finally:
            await stop_process(proc)


async def run_replay(config: ServiceConfig, path: Path, speed: float, shadow: bool) -> None:
    from service.replay import ReplayController, replay_url
    from service.runtime import Runtime

    if not await asyncio.to_thread(path.is_file):
        raise ServiceConfigError("file", str(path), "no such recording")
    runtime = Runtime(config, links=(replay_url(path, speed),), shadow=True, record=False,
                      expected_vehicles=0)
    try:
        await runtime.start()
        ctl = ReplayController(path, speed, shadow, runtime.bridge, owns_bridge=False)
        await ctl.prepare()
        runtime.replay = ctl
        await _serve_http(runtime, config)
    finally:
        await runtime.stop()


def serve_main(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
    except ServiceConfigError as exc:
        print(f"formation-gcs serve: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        asyncio.run(run_serve(config))
    except ServiceConfigError as exc:
        print(f"formation-gcs serve: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    return 0


def replay_main(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
        config = ServiceConfig(**{**{f: getattr(config, f) for f in config.__dataclass_fields__},
                                  "record": False, "time_scale": 1.0})
    except ServiceConfigError as exc:
        print(f"formation-gcs replay: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        asyncio.run(run_replay(config, args.file, args.speed, args.shadow))
    except ServiceConfigError as exc:
        print(f"formation-gcs replay: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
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
