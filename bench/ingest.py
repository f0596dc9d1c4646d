"""Ingest benchmark: N vehicles x R Hz of LOCAL_POSITION_NED + GLOBAL_POSITION_INT into one bridge.

    python -m bench.ingest [--vehicles 64] [--rate 50] [--seconds 20] [--json PATH]

The senders run in a separate process (so they do not compete for the bridge's core), one UDP
socket per vehicle like PX4 SITL instances, all to one ``udpin`` link. Frames are encoded in the
sender with per-vehicle sequence numbers; ``time_boot_ms`` carries the send time instead of the
boot time (CLOCK_MONOTONIC in µs mod 2^32, shared by both processes on Linux), so the bridge side
measures send -> state-update latency per message. Reported (medians over 2 s windows after a
warm-up): messages/s ingested, loss (sent - ingested, and sequence-gap drops), CPU share of the
bridge process (process_time / wall), p50/p99 latency.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import socket
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from fastcrc.crc16 import mcrf4xx

WINDOW_S = 2.0
WARMUP_S = 2.0
HEARTBEAT_ID, LOCAL_ID, GLOBAL_ID = 0, 32, 33
CRC_EXTRA = {HEARTBEAT_ID: 50, LOCAL_ID: 185, GLOBAL_ID: 104}
DEFAULT_JSON = Path("artifacts/bench_ingest.json")
_ROOT = str(Path(__file__).resolve().parent.parent)


def _now_us32() -> int:
    return (time.monotonic_ns() // 1000) & 0xFFFFFFFF


# --- sender process ---------------------------------------------------------------------------
def _frame(msgid: int, payload: bytes, seq: int, sysid: int) -> bytes:
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, 1,
                         msgid & 0xFFFF, msgid >> 16)
    crc = mcrf4xx(bytes((CRC_EXTRA[msgid],)), mcrf4xx(header[1:] + payload))
    return header + payload + struct.pack("<H", crc)


def run_sender(port: int, vehicles: int, rate: float, seconds: float, lead_s: float) -> None:
    """Send heartbeats for ``lead_s``, then positions at ``rate`` for ``seconds``; print counts."""
    socks = []
    for _ in range(vehicles):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        socks.append(s)
    dest = ("127.0.0.1", port)
    seq = [0] * vehicles
    hb_payload = struct.pack("<IBBBBB", 0, 2, 12, 1, 4, 3)
    sent = {"positions": 0, "heartbeats": 0, "send_errors": 0}

    def send(i: int, msgid: int, payload: bytes) -> bool:
        raw = _frame(msgid, payload, seq[i], i + 1)
        seq[i] = (seq[i] + 1) & 0xFF
        try:
            socks[i].sendto(raw, dest)
            return True
        except (BlockingIOError, OSError):
            sent["send_errors"] += 1
            return False

    t_start = time.monotonic()
    t_stream = t_start + lead_s
    t_end = t_stream + seconds
    next_hb = t_start
    next_tick = t_stream
    period = 1.0 / rate
    k = 0
    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        if now >= next_hb:
            for i in range(vehicles):
                sent["heartbeats"] += send(i, HEARTBEAT_ID, hb_payload)
            next_hb += 1.0
        if now >= next_tick:
            k += 1
            for i in range(vehicles):
                t_us = _now_us32()
                local = struct.pack("<Iffffff", t_us, 0.01 * k, float(i), -10.0, 1.0, 0.0, 0.0)
                glob = struct.pack("<IiiiihhhH", t_us, 473977420 + k, 85455940 + 700 * i,
                                   498000, 10000, 100, 0, 0, 0)
                sent["positions"] += send(i, LOCAL_ID, local)
                sent["positions"] += send(i, GLOBAL_ID, glob)
            next_tick += period
            if next_tick < time.monotonic() - period:  # fell behind: do not burst to catch up
                next_tick = time.monotonic() + period
        time.sleep(max(0.0, min(next_tick, next_hb) - time.monotonic()))
    for s in socks:
        s.close()
    print(json.dumps(sent), flush=True)


# --- bridge side ------------------------------------------------------------------------------
async def run_bench(vehicles: int, rate: float, seconds: float) -> dict:
    from mavlink_bridge import Bridge, BridgeConfig

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    lead_s = 1.5
    config = BridgeConfig(links=(f"udpin://127.0.0.1:{port}",), telemetry_rate_hz=rate,
                          origin=(47.397742, 8.545594, 488.0))
    latencies: list[float] = []
    count = [0]

    def on_message(sysid: int, msgid: int, msg) -> None:
        if msgid in (LOCAL_ID, GLOBAL_ID):
            count[0] += 1
            latencies.append(((_now_us32() - msg.time_boot_ms) & 0xFFFFFFFF) * 1e-3)

    windows: list[dict] = []
    async with Bridge(config) as bridge:
        bridge.add_listener(on_message)
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "bench.ingest", "--sender", "--port", str(port),
            "--vehicles", str(vehicles), "--rate", str(rate), "--seconds", str(seconds),
            "--lead", str(lead_s), stdout=subprocess.PIPE,
            cwd=_ROOT)
        await asyncio.sleep(lead_s + WARMUP_S)
        t_prev, cpu_prev, n_prev = time.monotonic(), time.process_time(), count[0]
        lat_prev = len(latencies)
        t_stop = t_prev + seconds - WARMUP_S  # the sender's stream ends here
        while time.monotonic() + WINDOW_S <= t_stop + 1e-3 or not windows:
            await asyncio.sleep(WINDOW_S)
            t, cpu, n = time.monotonic(), time.process_time(), count[0]
            lat = sorted(latencies[lat_prev:])
            windows.append({
                "messages_per_s": (n - n_prev) / (t - t_prev),
                "cpu_share": (cpu - cpu_prev) / (t - t_prev),
                "latency_p50_ms": lat[len(lat) // 2] if lat else None,
                "latency_p99_ms": lat[min(len(lat) - 1, int(len(lat) * 0.99))] if lat else None,
            })
            t_prev, cpu_prev, n_prev, lat_prev = t, cpu, n, len(latencies)
        out, _ = await proc.communicate()
        await asyncio.sleep(0.2)  # let the last datagrams in
        sent = json.loads(out.decode().strip().splitlines()[-1])
        stats = bridge.stats().total
        found = len(bridge.vehicles)
    all_lat = sorted(latencies)

    def med(key: str) -> float:
        return statistics.median(w[key] for w in windows if w[key] is not None)

    return {
        "vehicles": vehicles, "rate_hz": rate, "seconds": seconds,
        "offered_messages_per_s": vehicles * rate * 2,
        "vehicles_found": found,
        "messages_per_s_median": med("messages_per_s"),
        "cpu_share_median": med("cpu_share"),
        "latency_p50_ms_median": med("latency_p50_ms"),
        "latency_p99_ms_median": med("latency_p99_ms"),
        "latency_p99_ms_overall": all_lat[int(len(all_lat) * 0.99)] if all_lat else None,
        "sent_positions": sent["positions"], "ingested_positions": count[0],
        "lost_positions": sent["positions"] - count[0],
        "sequence_gap_drops": stats.drops, "bad_crc": stats.bad_crc,
        "parse_errors": stats.parse_errors, "sender_send_errors": sent["send_errors"],
        "windows": windows,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=64)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--sender", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--lead", type=float, default=1.5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.sender:
        run_sender(args.port, args.vehicles, args.rate, args.seconds, args.lead)
        return 0
    if args.seconds < WARMUP_S + WINDOW_S:
        ap.error(f"--seconds must be >= {WARMUP_S + WINDOW_S}")
    # Vehicles going silent when the sender stops is expected here: keep the output to figures.
    logging.getLogger("mavlink_bridge").setLevel(logging.ERROR)
    r = asyncio.run(run_bench(args.vehicles, args.rate, args.seconds))
    print(f"ingest: {r['vehicles']} vehicles x {r['rate_hz']:g} Hz x 2 messages "
          f"(offered {r['offered_messages_per_s']:.0f} msg/s), {r['seconds']:g} s, "
          f"medians over {len(r['windows'])} windows of {WINDOW_S:g} s")
    print(f"  ingested      {r['messages_per_s_median']:8.0f} msg/s")
    print(f"  loss          {r['lost_positions']} of {r['sent_positions']} sent "
          f"(sequence-gap drops {r['sequence_gap_drops']}, bad CRC {r['bad_crc']})")
    print(f"  bridge CPU    {100 * r['cpu_share_median']:8.1f} % of one core")
    print(f"  latency p50   {r['latency_p50_ms_median']:8.2f} ms   p99 "
          f"{r['latency_p99_ms_median']:.2f} ms (overall p99 {r['latency_p99_ms_overall']:.2f} ms)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(r, indent=2))
    print(f"  wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
