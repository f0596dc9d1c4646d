"""Benchmark: CPU cost of a flying stub fleet (``python -m sim_sitl_stub.bench --count 64``).

All vehicles take off and hover (driven in-process, no GCS commands), their telemetry goes to one
UDP sink that is drained; reports CPU seconds per wall second, the achieved simulated/wall ratio
and datagrams per second. A benchmark, not a test: numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import socket
import time

from .config import AutopilotName, StubConfig
from .fleet import StubFleet


async def measure(
    count: int, seconds: float, time_scale: float, autopilot: AutopilotName
) -> dict[str, float]:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    received = 0

    def drain() -> None:
        nonlocal received
        while True:
            try:
                sink.recv(65536)
            except BlockingIOError:
                return
            received += 1

    loop = asyncio.get_running_loop()
    loop.add_reader(sink.fileno(), drain)
    config = StubConfig(autopilot=autopilot, ready_after_s=0.0, time_scale=time_scale)
    try:
        async with StubFleet(
            count, config, base_port=None, gcs_port=sink.getsockname()[1]
        ) as fleet:
            for v in fleet.vehicles:
                ap = v.autopilot
                ap.arm(fleet.time)
                if autopilot == "ardupilot":
                    ap.set_mode(1, 4, 0, fleet.time)
                    for msgid in (1, 30, 32, 33, 245):
                        v.streams.set_rate(msgid, 10.0, fleet.time)
                ap.takeoff(
                    (math.nan,) * 6 + (config.home[2] + 3.0 if autopilot == "px4" else 3.0,),
                    fleet.time,
                )
            await fleet.sleep(1.0)
            received = 0
            cpu0, wall0, sim0 = time.process_time(), time.monotonic(), fleet.time
            await asyncio.sleep(seconds)
            cpu, wall, sim = time.process_time() - cpu0, time.monotonic() - wall0, fleet.time - sim0
            airborne = sum(not v.pm.on_ground for v in fleet.vehicles)
    finally:
        loop.remove_reader(sink.fileno())
        sink.close()
    return {
        "cpu_per_wall_s": cpu / wall,
        "sim_per_wall": sim / wall,
        "datagrams_per_s": received / wall,
        "airborne": airborne,
    }


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m sim_sitl_stub.bench")
    p.add_argument("--count", type=int, default=64)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    runs = [
        asyncio.run(measure(args.count, args.seconds, args.time_scale, args.autopilot))
        for _ in range(args.repeat)
    ]
    for key in runs[0]:
        values = sorted(r[key] for r in runs)
        runs_text = ", ".join(f"{v:.3f}" for v in values)
        print(f"{key}: median {values[len(values) // 2]:.3f}  (runs: {runs_text})")


if __name__ == "__main__":
    main()
