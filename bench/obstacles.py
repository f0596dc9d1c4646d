"""Far-obstacle benchmark: does the tick stay at its rate with 10,000 obstacles nobody is near?

    python -m bench.obstacles [--obstacles 10000] [--distance 1000] [--port 8107]
                              [--stub-base-port 15700] [--json PATH]

Starts ``formation-gcs serve --stub 4 --scenario case2`` as a subprocess (real time), adds
``--obstacles`` obstacles through ``POST /api/obstacles`` on a ring ``--distance`` m from the
course (a third of them moving at up to 2 m/s, a fifth prisms; none ever within sensing range),
then flies the case2 mission to its end. The tick periods are the differences of the ``t``
stamps of consecutive WebSocket state frames (the service time at which each tick started, so
delivery delays do not count); a skipped tick shows as a doubled period. Printed: median / p95 /
p99 / max of the period during the flight, skipped ticks, and whether every vehicle stayed in
OFFBOARD (share of frames in which one was not, lost vehicles), with /api/metrics for reference.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import os
import secrets
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

from bench.serve_process import serve_process

DEFAULT_JSON = Path("artifacts/bench_obstacles.json")
_ROOT = str(Path(__file__).resolve().parent.parent)
CONCURRENCY = 16
FLIGHT_TIMEOUT_S = 180.0


def far_obstacle(i: int, rng: np.random.Generator, distance: float) -> dict[str, Any]:
    a = rng.uniform(0.0, 2.0 * math.pi)
    r = distance + rng.uniform(0.0, 500.0)
    cx, cy = 15.0 + r * math.cos(a), r * math.sin(a)       # about the middle of the course
    velocity = [float(v) for v in rng.uniform(-2.0, 2.0, 2)] if i % 3 == 0 else [0.0, 0.0]
    if i % 5 == 0:
        return {"kind": "prism", "velocity": velocity,
                "vertices": [[cx, cy], [cx + 4.0, cy], [cx + 2.0, cy + 3.0]]}
    return {"kind": "cylinder", "center": [cx, cy], "radius": float(rng.uniform(0.5, 3.0)),
            "velocity": velocity}


def summary(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None, "p99": None, "max": None}
    arr = np.asarray(values, float)
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)),
            "p99": float(np.percentile(arr, 99)), "max": float(arr.max())}


async def wait_fleet(c: httpx.AsyncClient, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            vs = (await c.get("/api/fleet")).json()["vehicles"]
            if len(vs) >= n and all(v["position"] is not None for v in vs):
                return
        except httpx.HTTPError:
            pass
        await asyncio.sleep(0.2)
    raise RuntimeError(f"fleet of {n} not ready after {timeout_s} s")


async def add_obstacles(c: httpx.AsyncClient, n: int, distance: float) -> float:
    rng = np.random.default_rng(8)
    bodies = [far_obstacle(i, rng, distance) for i in range(n)]
    queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    for b in bodies:
        queue.put_nowait(b)

    async def worker() -> None:
        while not queue.empty():
            body = queue.get_nowait()
            r = await c.post("/api/obstacles", json=body)
            if r.status_code != 201:
                raise RuntimeError(f"POST /api/obstacles: {r.status_code} {r.text[:200]}")

    t0 = time.monotonic()
    await asyncio.gather(*(worker() for _ in range(CONCURRENCY)))
    return time.monotonic() - t0


class Frames:
    def __init__(self, url: str) -> None:
        self.url = url
        self.frames: list[dict[str, Any]] = []
        self.recording = False
        self.task: asyncio.Task[None] | None = None

    async def run(self) -> None:
        async with websockets.connect(self.url, max_size=None) as ws:
            async for raw in ws:
                msg = json.loads(raw)
                if msg.get("type") == "state" and self.recording:
                    self.frames.append({"t": msg["t"], "tick": msg["tick"],
                                        "modes": [v["mode"] for v in msg["vehicles"]],
                                        "lost": [v["lost"] for v in msg["vehicles"]],
                                        "obstacles": len(msg["obstacles"]),
                                        "mission": msg["mission"]["state"]})


async def fly(base: str, ws_url: str, token: str, n_obstacles: int, distance: float
              ) -> dict[str, Any]:
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30) as c:
        await wait_fleet(c, 4)
        add_s = await add_obstacles(c, n_obstacles, distance) if n_obstacles else 0.0
        stored = len((await c.get("/api/obstacles")).json()["obstacles"])
        frames = Frames(ws_url)
        frames.task = asyncio.create_task(frames.run())
        r = await c.post("/api/mission/start")
        if r.status_code != 200:
            raise RuntimeError(f"mission start: {r.status_code} {r.text}")
        deadline = time.monotonic() + FLIGHT_TIMEOUT_S
        state = ""
        while time.monotonic() < deadline:
            state = (await c.get("/api/mission")).json()["state"]
            frames.recording = state in ("flying", "holding")
            if state in ("holding", "completed", "aborted", "landing"):
                break
            await asyncio.sleep(0.2)
        metrics = (await c.get("/api/metrics")).json()
        frames.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
            await frames.task
    fl = frames.frames
    periods = [(b["t"] - a["t"]) * 1e3 for a, b in itertools.pairwise(fl)
               if b["tick"] > a["tick"]]
    skipped = sum(max(0, round(p / 100.0) - 1) for p in periods)
    not_offboard = sum(1 for f in fl if any(m != "OFFBOARD" for m in f["modes"]))
    lost = sum(1 for f in fl if any(f["lost"]))
    return {"obstacles_stored": stored, "add_s": round(add_s, 1), "final_state": state,
            "frames": len(fl), "tick_period_ms": summary(periods), "skipped_ticks": skipped,
            "frames_not_all_offboard": not_offboard, "frames_with_lost_vehicle": lost,
            "obstacles_per_frame_max": max((f["obstacles"] for f in fl), default=0),
            "service_metrics": {k: metrics.get(k) for k in ("tick_period_ms", "solve_ms",
                                                             "skipped_ticks", "loop_errors",
                                                             "collisions")}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obstacles", type=int, default=10_000)
    ap.add_argument("--distance", type=float, default=1000.0, help="m from the course")
    ap.add_argument("--port", type=int, default=8107)
    ap.add_argument("--stub-base-port", type=int, default=15700)
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = ap.parse_args(argv)
    token = secrets.token_urlsafe(16)
    with tempfile.TemporaryDirectory() as rec:
        cmd = [sys.executable, "-m", "service.cli", "serve", "--stub", "4", "--scenario",
               "case2", "--port", str(args.port), "--stub-base-port", str(args.stub_base_port),
               "--token", token, "--record-dir", rec]
        env = {**os.environ, "PYTHONPATH": _ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
        # The service's output goes to a file: a pipe nobody reads fills up and blocks it.
        log_path = Path(rec) / "serve.log"
        with serve_process(cmd, log_path, cwd=_ROOT, env=env):
            base = f"http://127.0.0.1:{args.port}"
            out = asyncio.run(fly(base, f"ws://127.0.0.1:{args.port}/ws?token={token}",
                                  token, args.obstacles, args.distance))
    out["loadavg"] = os.getloadavg()
    p = out["tick_period_ms"]
    print(f"{out['obstacles_stored']} obstacles stored (added in {out['add_s']} s), "
          f"mission {out['final_state']}, {out['frames']} frames in flight")
    print(f"tick period ms: median {p['median']:.1f}  p95 {p['p95']:.1f}  p99 {p['p99']:.1f}  "
          f"max {p['max']:.1f}; skipped ticks {out['skipped_ticks']}")
    print(f"frames with a vehicle not in OFFBOARD: {out['frames_not_all_offboard']}, with a lost "
          f"vehicle: {out['frames_with_lost_vehicle']}; obstacles per frame <= "
          f"{out['obstacles_per_frame_max']}; load average {out['loadavg']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
