"""Helpers for the dashboard tests and bench: launchers for the service (real, or the real app
on a fake service) and a headless Chromium.

`start_fake` serves the real app (service.app.create_app: routes, validation, errors, auth, WS)
over tests/fake_station.py's FakeStation, whose fleet is a closed form instead of MAVLink, so the
page can be driven where the loopback service cannot go (the token prompt, drones too close)
and the FPS bench can feed 32 drones without 32 stubs. The browser tests of the flow run
against the real service (`start_service`, `start_harness`).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import ports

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
    """A TCP (and UDP) port on 127.0.0.1 from this test worker's block (tests/ports.py)."""
    return ports.free_port()


# ---- the real app on a fake service ---------------------------------------------------------


def run_fake(port: int, options: dict[str, Any]) -> None:
    """The real app (``create_app``) over ``FakeStation(**options)`` on 127.0.0.1:port, with
    the recordings in ``options["record_dir"]`` (blocking; run it in a subprocess)."""

    async def main() -> None:
        import uvicorn
        from fake_station import FakeStation

        from service.app import create_app

        opts = dict(options)
        station = FakeStation(Path(opts.pop("record_dir")), **opts)
        server = uvicorn.Server(uvicorn.Config(create_app(station), host="127.0.0.1", port=port,
                                               log_level="warning", lifespan="off"))
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, lambda: setattr(server, "should_exit", True))
        ticks = asyncio.create_task(station.run(), name="fake-ticks")
        try:
            await server.serve()
        finally:
            ticks.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ticks

    asyncio.run(main())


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
        from service.startup import configured_scenario
        from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port

        count = int(options.get("count", 4))
        # Picked by the test process (start_harness): this one has no test port allocator.
        base = int(options.get("stub_base_port") or free_udp_base_port(count))
        config = load_config(None, {
            "port": port, "scenario": options.get("scenario", "case2"),
            "time_scale": float(options.get("time_scale", 3.0)), "stub": count,
            "stub_base_port": base, "record_dir": options.get("record_dir"),
        })  # fmt: skip
        links = tuple(f"udpin://127.0.0.1:{base + i}" for i in range(count))
        runtime = Runtime(config, scenario=configured_scenario(config), links=links)
        fleet = StubFleet(count, StubConfig(time_scale=config.time_scale), base_port=base)
        loop = asyncio.get_running_loop()
        silenced = asyncio.Event()
        loop.add_signal_handler(signal.SIGUSR1, silenced.set)
        server = uvicorn.Server(uvicorn.Config(create_app(runtime.station), host="127.0.0.1",
                                               port=port, log_level="warning", lifespan="off"))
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
    """`run_fake` in a subprocess; `options` are FakeStation's (count, token, spacing, ...)."""
    port = free_port()
    options = {**options, "record_dir": str(log_dir / "recordings")}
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
    # The stub ports too come from this worker's allocator: the subprocess has none of its own.
    options = {**options, "record_dir": str(options.get("record_dir") or log_dir / "recordings"),
               "stub_base_port": ports.free_ports(count)}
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
