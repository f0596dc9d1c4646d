"""What every attack family shares: the result row, the WebSocket monitor, the figures read
from its frames and :class:`AttackBase` (the HTTP client and the fleet/mission helpers)."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import websockets

ROOT = str(Path(__file__).resolve().parents[2])
DEFAULT_JSON = Path("artifacts/bench_attack.json")
BAD_NUMBERS = ("NaN", "Infinity", "-Infinity", "1e400", "1e308")
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12


@dataclass
class Row:
    item: int
    tried: str
    count: str
    happened: str
    figure: str
    ok: bool


class Monitor:
    """One WebSocket reader: every state frame (reduced) and every event, with wall time."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.frames: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.task: asyncio.Task[None] | None = None

    async def run(self) -> None:
        async with websockets.connect(self.url, max_size=None) as ws:
            async for raw in ws:
                msg = json.loads(raw)
                now = time.monotonic()
                if msg.get("type") == "state":
                    self.frames.append({
                        "w": now, "t": msg["t"], "tick": msg["tick"],
                        "modes": {v["id"]: v["mode"] for v in msg["vehicles"]},
                        "pos": {v["id"]: v["position"] for v in msg["vehicles"]},
                        "lost": [v["id"] for v in msg["vehicles"] if v["lost"]],
                        "sources": Counter(o["source"] for o in msg["obstacles"]),
                        "mission": msg.get("mission", {}).get("state")})
                elif msg.get("type") == "event":
                    self.events.append({"w": now, **msg})

    def since(self, w0: float, w1: float | None = None) -> list[dict[str, Any]]:
        w1 = math.inf if w1 is None else w1
        return [f for f in self.frames if w0 <= f["w"] <= w1]

    def events_since(self, w0: float, w1: float | None = None) -> list[dict[str, Any]]:
        w1 = math.inf if w1 is None else w1
        return [e for e in self.events if w0 <= e["w"] <= w1]


def periods_ms(frames: list[dict[str, Any]]) -> list[float]:
    return [(b["t"] - a["t"]) * 1e3 for a, b in itertools.pairwise(frames) if b["tick"] > a["tick"]]


def fmt(s: dict[str, float | None]) -> str:
    if s["median"] is None:
        return "no ticks"
    return (f"{s['median']:.0f} / {s['p95']:.0f} / {s['p99']:.0f} / {s['max']:.0f} ms")


def not_offboard(frames: list[dict[str, Any]], ids: set[int]) -> int:
    return sum(1 for f in frames if any(f["modes"].get(i) != "OFFBOARD" for i in ids))


def strict_json(text: str) -> bool:
    def refuse(c: str) -> None:
        raise ValueError(c)
    try:
        json.loads(text, parse_constant=refuse)
    except ValueError:
        return False
    return True


class AttackBase:
    def __init__(self, base: str, monitor: Monitor, pid: int, record_dir: Path,
                 stub_base_port: int, http_port: int) -> None:
        self.base = base
        self.c = httpx.AsyncClient(base_url=base, timeout=60)
        self.m = monitor
        self.pid = pid
        self.record_dir = record_dir
        self.vport = stub_base_port          # the service's udpin port of vehicle 1
        self.http_port = http_port
        self.fleet_ids = {1, 2, 3, 4}

    # helpers -------------------------------------------------------------------------------
    async def fleet(self) -> dict[str, Any]:
        return (await self.c.get("/api/fleet")).json()

    async def mission_state(self) -> str:
        return (await self.c.get("/api/mission")).json()["state"]

    async def ensure_flying(self, timeout_s: float = 60.0) -> str:
        """Start the mission again if it has ended, and wait until it flies."""
        state = await self.mission_state()
        if state in ("idle", "holding", "completed", "aborted"):
            await self.c.post("/api/mission/start")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            state = await self.mission_state()
            if state == "flying":
                return state
            if state == "aborted":
                return state
            await asyncio.sleep(0.2)
        return state

    async def wait_state(self, states: tuple[str, ...], timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        state = ""
        while time.monotonic() < deadline:
            state = await self.mission_state()
            if state in states:
                return state
            await asyncio.sleep(0.3)
        return state

    def cpu_s(self) -> float:
        """CPU time of the service process (user + system), s."""
        fields = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return -1

    async def send_json_text(self, method: str, path: str, text: str | bytes) -> httpx.Response:
        body = text.encode() if isinstance(text, str) else text
        return await self.c.request(method, path, content=body,
                                    headers={"Content-Type": "application/json"})

    def geo_of(self, fleet: dict[str, Any], ned: list[float], east_extra: float = 0.0
               ) -> tuple[float, float, float]:
        lat0, lon0, alt0 = fleet["origin"]
        n, e, d = ned[0], ned[1] + east_extra, ned[2]
        lat = lat0 + math.degrees(n / 6_378_137.0)
        lon = lon0 + math.degrees(e / (6_378_137.0 * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - d


def id_list(ids: list[int]) -> str:
    if len(ids) <= 8:
        return str(ids) if ids else "none"
    return f"{len(ids)} ({', '.join(map(str, ids[:5]))}, ... {ids[-1]})"


def env(root: str = ROOT) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
