"""case2 over lossy, delayed links: ``python -m bench.lossy [--runs N] [--no-delay-compensation]``.

The stub fleet runs in its own process (``python -m sim_sitl_stub --loss --latency --wind``, as
an operator would start it) and the service in this one, driven through its REST API like the
e2e tests. Prints, per run and as median / max over runs: collisions, worst separation and
clearance, formation RMS while flying, late solves, brakes and whether the goal was reached.
Figures are the service's own view (reported positions), the same ones /api/metrics shows.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import statistics
import sys
import time
from dataclasses import dataclass
from typing import Any

import httpx

from service.config import ServiceConfig
from service.testing import running_service


@dataclass
class Flight:
    reached: bool
    collisions: int
    worst_separation_m: float | None
    worst_clearance_m: float | None
    formation_rms_m: float | None
    late_solves: int
    brakes: int
    solve_p95_ms: float | None
    links_lost: int
    solve_median_ms: float | None = None
    solve_p99_ms: float | None = None
    solve_max_ms: float | None = None


async def _start_stubs(count: int, base: int, loss: float, latency: float,
                       wind: tuple[float, float, float], seed: int) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sim_sitl_stub", "--count", str(count), "--base-port", str(base),
        "--loss", repr(loss), "--latency", repr(latency), "--wind", ",".join(map(repr, wind)),
        "--seed", str(seed), stdout=asyncio.subprocess.DEVNULL)


async def fly(*, base_port: int, loss: float, latency: float, wind: tuple[float, float, float],
              seed: int, delay_compensation: bool, timeout_s: float = 240.0,
              state_estimation: bool = True) -> Flight:
    count = 4
    stubs = await _start_stubs(count, base_port, loss, latency, wind, seed)
    links = tuple(f"udpin://127.0.0.1:{base_port + i}" for i in range(count))
    cfg = ServiceConfig(scenario="case2", links=links, record=False,
                        state_estimation=state_estimation,
                        **({} if delay_compensation else {"delay_compensation": False}))
    errors: list[float] = []
    lost = 0
    try:
        async with running_service(cfg, count=0) as svc, httpx.AsyncClient(
                base_url=svc.base_url, timeout=10) as c:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                vs = (await c.get("/api/fleet")).json()["vehicles"]
                if len(vs) >= count and all(v["position"] is not None for v in vs):
                    break
                await asyncio.sleep(0.2)
            r = await c.put("/api/mission", json={"type": "case2", "altitude_m": 10})
            r.raise_for_status()
            (await c.post("/api/mission/start")).raise_for_status()
            reached = False
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                m = (await c.get("/api/mission")).json()
                if m["state"] == "flying":
                    fe = (await c.get("/api/metrics")).json()["formation_error_m"]
                    if fe is not None:
                        errors.append(fe)
                if m["state"] == "holding":
                    reached = m["progress"] == 1.0
                    break
                if m["state"] in ("aborted", "idle", "failed"):
                    break
                await asyncio.sleep(0.2)
            met = (await c.get("/api/metrics")).json()
            lost = sum(1 for e in svc.runtime.recent_events if e.get("kind") == "link_lost")
    finally:
        with contextlib.suppress(ProcessLookupError):
            stubs.terminate()
        await stubs.wait()
    rms = math.sqrt(sum(e * e for e in errors) / len(errors)) if errors else None
    return Flight(reached, met["collisions"], met["worst_separation_m"], met["worst_clearance_m"],
                  rms, met["late_solves"], met["fallbacks"]["brake"], met["solve_ms"].get("p95"),
                  lost, met["solve_ms"].get("median"), met["solve_ms"].get("p99"),
                  met["solve_ms"].get("max"))


def _summary(name: str, values: list[Any]) -> str:
    vals = [v for v in values if v is not None]
    if not vals:
        return f"{name}: n/a"
    return (f"{name}: median {statistics.median(vals):.3g}  min {min(vals):.3g}  "
            f"max {max(vals):.3g}")


async def main_async(args: argparse.Namespace) -> None:
    flights = []
    for i in range(args.runs):
        f = await fly(base_port=args.base_port, loss=args.loss, latency=args.latency,
                      wind=(args.wind, 0.0, 0.0), seed=args.seed + i,
                      delay_compensation=not args.no_delay_compensation,
                      state_estimation=not args.no_state_estimation)
        print(f"run {i}: {f}", flush=True)
        flights.append(f)
    for key in ("collisions", "worst_separation_m", "worst_clearance_m", "formation_rms_m",
                "late_solves", "brakes", "solve_median_ms", "solve_p95_ms", "solve_p99_ms",
                "solve_max_ms", "links_lost"):
        print(_summary(key, [getattr(f, key) for f in flights]))
    print(f"reached goal: {sum(f.reached for f in flights)}/{len(flights)}")


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m bench.lossy", description=__doc__)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--loss", type=float, default=0.2)
    p.add_argument("--latency", type=float, default=0.2)
    p.add_argument("--wind", type=float, default=0.5, help="north wind, m/s")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--base-port", type=int, default=15200)
    p.add_argument("--no-delay-compensation", action="store_true")
    p.add_argument("--no-state-estimation", action="store_true")
    asyncio.run(main_async(p.parse_args()))


if __name__ == "__main__":
    main()
