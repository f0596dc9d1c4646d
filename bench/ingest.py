"""Ingest benchmark: N vehicles x R Hz of LOCAL_POSITION_NED + GLOBAL_POSITION_INT into one bridge.

    python -m bench.ingest [--source stub|synthetic] [--vehicles 64] [--rate 50] [--seconds 20]
                           [--json PATH]

The vehicles run in a separate process (so they do not compete for the bridge's core), one UDP
socket per vehicle like PX4 SITL instances, all to one ``udpin`` link. Two sources:

``stub`` (default): ``python -m sim_sitl_stub --count N --gcs-port P`` (PX4 personality); the
bridge discovers the vehicles and asks for both position messages at R Hz with
MAV_CMD_SET_MESSAGE_INTERVAL, as it would a real fleet. Loss is counted from sequence-number gaps
(the stubs send every message of a vehicle from one counter). The stubs stamp ``time_boot_ms``
with their own clock (simulated time at time scale 1, which runs with CLOCK_MONOTONIC), so the
latency reported is relative to the fastest message of each vehicle in each 2 s window (its
clock offset is unknown): send -> state-update latency minus its minimum, at 1 ms resolution,
including the spread of the stub's own sends within one scheduler tick.

``synthetic``: a minimal sender that packs the frames itself with per-vehicle sequence numbers;
``time_boot_ms`` carries the send time instead of the boot time (CLOCK_MONOTONIC in µs mod 2^32,
shared by both processes on Linux), so the bridge side measures the absolute send ->
state-update latency per message, and ``sent - ingested`` is exact.

Reported (medians over 2 s windows after a warm-up): messages/s ingested, loss, CPU share of the
bridge process (process_time / wall), p50/p99 latency.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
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
SOURCES = ("stub", "synthetic")
DISCOVERY_TIMEOUT_S = 30.0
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
def _percentile(sorted_values: list[float], q: float) -> float | None:
    if not sorted_values:
        return None
    return sorted_values[min(len(sorted_values) - 1, int(len(sorted_values) * q))]


async def run_bench(vehicles: int, rate: float, seconds: float, source: str = "stub") -> dict:
    from mavlink_bridge import Bridge, BridgeConfig

    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    lead_s = 2.5  # admission: 3 heartbeats (1 Hz) over >= 1 s before positions count
    config = BridgeConfig(links=(f"udpin://127.0.0.1:{port}",), telemetry_rate_hz=rate,
                          origin=(47.397742, 8.545594, 488.0))
    # (sysid, receive time - message stamp, ms) per position message, in arrival order.
    samples: list[tuple[int, float]] = []
    stub = source == "stub"

    def on_message(sysid: int, msgid: int, msg) -> None:
        if msgid in (LOCAL_ID, GLOBAL_ID):
            if stub:  # the stub stamps ms of its own clock
                samples.append((sysid, time.monotonic() * 1000.0 - msg.time_boot_ms))
            else:     # the synthetic sender stamps µs of CLOCK_MONOTONIC
                samples.append((sysid, ((_now_us32() - msg.time_boot_ms) & 0xFFFFFFFF) * 1e-3))

    bounds: list[tuple[int, int, float, float, float]] = []  # (first, end, wall, cpu, gaps)
    async with Bridge(config) as bridge:
        bridge.add_listener(on_message)
        if stub:
            cmd = [sys.executable, "-m", "sim_sitl_stub", "--count", str(vehicles),
                   "--autopilot", "px4", "--gcs-port", str(port), "--time-scale", "1",
                   "--ready-after", "0"]
        else:
            cmd = [sys.executable, "-m", "bench.ingest", "--sender", "--port", str(port),
                   "--vehicles", str(vehicles), "--rate", str(rate), "--seconds", str(seconds),
                   "--lead", str(lead_s)]
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=subprocess.PIPE, cwd=_ROOT)
        try:
            if stub:
                found_ids = await bridge.wait_for_vehicles(vehicles, DISCOVERY_TIMEOUT_S)
                if len(found_ids) < vehicles:
                    raise RuntimeError(f"only {len(found_ids)} of {vehicles} stub vehicles found "
                                       f"within {DISCOVERY_TIMEOUT_S:.0f} s")
                await asyncio.sleep(WARMUP_S)  # rate requests answered, streams at R Hz
            else:
                await asyncio.sleep(lead_s + WARMUP_S)
            t_prev, cpu_prev = time.monotonic(), time.process_time()
            n_prev, gaps_prev = len(samples), bridge.stats().total.drops
            t_stop = t_prev + seconds - WARMUP_S  # the synthetic sender's stream ends here
            while time.monotonic() + WINDOW_S <= t_stop + 1e-3 or not bounds:
                await asyncio.sleep(WINDOW_S)
                t, cpu, n = time.monotonic(), time.process_time(), len(samples)
                gaps = bridge.stats().total.drops
                bounds.append((n_prev, n, t - t_prev, cpu - cpu_prev, gaps - gaps_prev))
                t_prev, cpu_prev, n_prev, gaps_prev = t, cpu, n, gaps
            measured_positions = len(samples) - bounds[0][0]
            measured_s = sum(b[2] for b in bounds)
            if stub:
                proc.send_signal(signal.SIGTERM)
            out, _ = await asyncio.wait_for(proc.communicate(), 30)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        await asyncio.sleep(0.2)  # let the last datagrams in
        stats = bridge.stats().total
        found = len(bridge.vehicles)
    if stub:
        # Per vehicle and window: the stub's simulated clock slips behind CLOCK_MONOTONIC when
        # its process stalls for more than a tick (sim_sitl_stub.clock), which would shift a
        # floor taken over the whole run.
        lat_all = [0.0] * len(samples)
        for first, end, *_ in bounds:
            floor: dict[int, float] = {}
            for sysid, d in samples[first:end]:
                floor[sysid] = min(d, floor.get(sysid, d))
            for k in range(first, end):
                sysid, d = samples[k]
                lat_all[k] = d - floor[sysid]
        sent = None
    else:
        lat_all = [d for _, d in samples]
        sent = json.loads(out.decode().strip().splitlines()[-1])
    windows = []
    for first, end, wall, cpu, gaps in bounds:
        lat = sorted(lat_all[first:end])
        windows.append({
            "messages_per_s": (end - first) / wall,
            "cpu_share": cpu / wall,
            "sequence_gap_drops": gaps,
            "latency_p50_ms": _percentile(lat, 0.5),
            "latency_p99_ms": _percentile(lat, 0.99),
        })
    measured_lat = sorted(lat_all[bounds[0][0]:bounds[-1][1]])

    def med(key: str) -> float:
        return statistics.median(w[key] for w in windows if w[key] is not None)

    result = {
        "source": source, "vehicles": vehicles, "rate_hz": rate, "seconds": seconds,
        "offered_messages_per_s": vehicles * rate * 2,
        "vehicles_found": found,
        "messages_per_s_median": med("messages_per_s"),
        "messages_per_s_mean": measured_positions / measured_s,
        "cpu_share_median": med("cpu_share"),
        "latency_p50_ms_median": med("latency_p50_ms"),
        "latency_p99_ms_median": med("latency_p99_ms"),
        "latency_p99_ms_overall": _percentile(measured_lat, 0.99),
        "latency_kind": ("relative to each vehicle's fastest message per window" if stub
                         else "absolute"),
        "ingested_positions": len(samples),
        "sequence_gap_drops": stats.drops, "bad_crc": stats.bad_crc,
        "parse_errors": stats.parse_errors,
        "sequence_gap_drops_measured": sum(w["sequence_gap_drops"] for w in windows),
        "windows": windows,
    }
    if sent is not None:
        result.update({"sent_positions": sent["positions"],
                       "lost_positions": sent["positions"] - len(samples),
                       "sender_send_errors": sent["send_errors"]})
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", choices=SOURCES, default="stub",
                    help="stub: sim_sitl_stub vehicles (default); synthetic: minimal sender with "
                         "absolute latency stamps")
    ap.add_argument("--vehicles", type=int, default=64)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--sender", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--lead", type=float, default=2.5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.sender:
        run_sender(args.port, args.vehicles, args.rate, args.seconds, args.lead)
        return 0
    if args.seconds < WARMUP_S + WINDOW_S:
        ap.error(f"--seconds must be >= {WARMUP_S + WINDOW_S}")
    # Vehicles going silent when the sender stops is expected here: keep the output to figures.
    logging.getLogger("mavlink_bridge").setLevel(logging.ERROR)
    r = asyncio.run(run_bench(args.vehicles, args.rate, args.seconds, args.source))
    print(f"ingest ({r['source']}): {r['vehicles']} vehicles x {r['rate_hz']:g} Hz x 2 messages "
          f"(offered {r['offered_messages_per_s']:.0f} msg/s), {r['seconds']:g} s, "
          f"medians over {len(r['windows'])} windows of {WINDOW_S:g} s")
    print(f"  ingested      {r['messages_per_s_median']:8.0f} msg/s "
          f"(mean {r['messages_per_s_mean']:.0f}), {r['vehicles_found']} vehicles")
    if "sent_positions" in r:
        print(f"  loss          {r['lost_positions']} of {r['sent_positions']} sent "
              f"(sequence-gap drops {r['sequence_gap_drops']}, bad CRC {r['bad_crc']})")
    else:
        print(f"  loss          {r['sequence_gap_drops_measured']} sequence-gap drops while "
              f"measured ({r['sequence_gap_drops']} in all, bad CRC {r['bad_crc']})")
    print(f"  bridge CPU    {100 * r['cpu_share_median']:8.1f} % of one core")
    print(f"  latency p50   {r['latency_p50_ms_median']:8.2f} ms   p99 "
          f"{r['latency_p99_ms_median']:.2f} ms (overall p99 {r['latency_p99_ms_overall']:.2f} ms;"
          f" {r['latency_kind']})")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(r, indent=2))
    print(f"  wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
