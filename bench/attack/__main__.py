"""``python -m bench.attack``: start the service, run the items in order, print the table."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import httpx
import websockets

import bench.attack as _package
from bench.attack.common import (
    DEFAULT_JSON,
    ROOT,
    Monitor,
    Row,
    env,
)
from bench.attack.files import FileAttacks
from bench.attack.http import HttpAttacks
from bench.attack.mavlink import MavlinkAttacks
from bench.serve_process import serve_process

_DESCRIPTION = (_package.__doc__ or "").splitlines()[0]


class Attack(HttpAttacks, MavlinkAttacks, FileAttacks):
    """Every item against one service (the families share AttackBase's client and monitor)."""


async def wait_fleet(c: httpx.AsyncClient, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(httpx.HTTPError, KeyError, ValueError):
            vs = (await c.get("/api/fleet")).json()["vehicles"]
            if len(vs) >= n and all(v["position"] is not None for v in vs):
                return
        await asyncio.sleep(0.3)
    raise RuntimeError(f"fleet of {n} not ready after {timeout_s} s")


async def run(args: argparse.Namespace, pid: int, record_dir: Path) -> list[Row]:
    base = f"http://127.0.0.1:{args.port}"
    monitor = Monitor(f"ws://127.0.0.1:{args.port}/ws")
    a = Attack(base, monitor, pid, record_dir, args.stub_base_port, args.port)
    only = set(args.only)
    rows: list[Row] = []

    async def item(n: int, coro: Any) -> None:
        if n not in only:
            coro.close()
            return
        t0 = time.monotonic()
        try:
            out = await asyncio.wait_for(coro, 240)
        except Exception as exc:  # an item that breaks is a row, not the end of the run
            out = Row(n, "(item failed)", "-", f"{type(exc).__name__}: {exc}"[:200], "-", False)
        rows.extend(out if isinstance(out, list) else [out])
        print(f"  item {n} done in {time.monotonic() - t0:.0f} s", file=sys.stderr)

    try:
        await wait_fleet(a.c, 4)
        monitor.task = asyncio.create_task(monitor.run())
        await asyncio.sleep(1.0)
        await item(8, a.item8())            # needs an idle mission
        r = await a.c.post("/api/mission/start")
        if r.status_code != 200:
            raise RuntimeError(f"mission start: {r.status_code} {r.text[:200]}")
        state = await a.wait_state(("flying",), 90.0)
        print(f"  mission {state}", file=sys.stderr)
        await item(1, a.item1())
        await item(2, a.item2())
        await item(4, a.item4())
        await item(5, a.flood(100_000, False))
        await item(6, a.item6())
        await item(7, a.item7())
        await item(9, a.item9())
        await item(3, a.item3())
        # last: the admitted forgeries stay in the fleet for the rest of the run
        await item(5, a.flood(20_000, True))
    finally:
        if monitor.task is not None:
            monitor.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
                await monitor.task
        await a.c.aclose()
    return sorted(rows, key=lambda r: r.item)


def table(rows: list[Row]) -> str:
    out = ["| # | what was tried | how many | what happened | figure | as expected |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        cells = [str(r.item), r.tried, r.count, r.happened, r.figure, "yes" if r.ok else "**no**"]
        out.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=_DESCRIPTION)
    ap.add_argument("--port", type=int, default=8113)
    ap.add_argument("--stub-base-port", type=int, default=16300)
    ap.add_argument("--only", type=lambda s: [int(x) for x in s.split(",")],
                    default=list(range(1, 10)), help="items to run, e.g. 1,2,5")
    ap.add_argument("--budget-s", type=float, default=600.0, help="the run stops after this")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--service-root", default=ROOT,
                    help="checkout whose service is attacked (default: this one)")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as rec:
        record_dir = Path(rec) / "recordings"
        record_dir.mkdir()
        cmd = [sys.executable, "-m", "service.cli", "serve", "--stub", "4", "--scenario", "case2",
               "--port", str(args.port), "--stub-base-port", str(args.stub_base_port),
               "--time-scale", "1", "--record-dir", str(record_dir)]
        log_path = Path(rec) / "serve.log"
        with serve_process(cmd, log_path, cwd=args.service_root,
                           env=env(args.service_root)) as proc:
            rows = asyncio.run(asyncio.wait_for(run(args, proc.pid, record_dir), args.budget_s))
    load1 = os.getloadavg()
    print(" ".join(cmd[2:]))
    print(table(rows))
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, after "
          f"{load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"rows": [asdict(r) for r in rows], "load_before": load0,
                                     "load_after": load1}, indent=2))
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
