"""Issue 8 attack re-run: try every observation of issue 8 against a flying service, print a table.

    python -m bench.attack [--port 8113] [--stub-base-port 16300] [--only 1,2,...]
                           [--json PATH] [--budget-s 600]

Starts ``formation-gcs serve --stub 4 --scenario case2 --time-scale 1`` as a subprocess on
loopback, runs item 8 (replay of bad files; needs an idle mission) first, then starts the case2
mission and runs the other items while it flies (restarting the mission from ``holding`` when an
item needs it flying). Each item is short (seconds), bounded in count, and the whole run stops by
itself after ``--budget-s``. Everything goes to 127.0.0.1 only. A WebSocket monitor records
every state frame (tick stamps, modes, obstacles) and event, which the items read their figures
from: tick period = difference of the ``t`` stamps of consecutive state frames.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import os
import random
import socket
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import websockets

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bench.obstacles import add_obstacles, summary
from bench.serve_process import serve_process

_ROOT = str(Path(__file__).resolve().parent.parent)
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


class Attack:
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

    # items ---------------------------------------------------------------------------------
    async def item1(self) -> Row:
        m0 = (await self.c.get("/api/metrics")).json()
        r = await self.send_json_text("POST", "/api/obstacles",
                                      '{"kind":"cylinder","center":[700,700],"radius":1,'
                                      '"velocity":[1e308,0]}')
        w0 = time.monotonic()
        await asyncio.sleep(3.0)
        m1 = (await self.c.get("/api/metrics")).json()
        health = (await self.c.get("/api/health")).json()
        fr = self.m.since(w0)
        no = not_offboard(fr, self.fleet_ids)
        ok = (r.status_code == 422 and m1["ticks"] > m0["ticks"] + 20
              and health["status"] in ("healthy", "degraded") and no == 0
              and m1["loop_errors"] == m0["loop_errors"])
        return Row(1, "POST /api/obstacles velocity [1e308,0]", "1 request, 3 s watched",
                   f"{r.status_code}; health {health['status']}; loop_errors "
                   f"{m0['loop_errors']}->{m1['loop_errors']}; frames not all OFFBOARD "
                   f"{no}/{len(fr)}",
                   f"ticks {m0['ticks']}->{m1['ticks']} (+{m1['ticks'] - m0['ticks']} in 3 s)", ok)

    def bad_bodies(self) -> list[tuple[str, str, str, str]]:
        """(field, method, path, JSON text with X for the bad number)."""
        return [
            ("mission altitude_m", "PUT", "/api/mission",
             '{"type":"waypoints","altitude_m":X,"waypoints":[{"position":[0,0,-5],"speed":1}]}'),
            ("waypoint speed", "PUT", "/api/mission",
             '{"type":"waypoints","altitude_m":5,"waypoints":[{"position":[0,0,-5],"speed":X}]}'),
            ("waypoint position", "PUT", "/api/mission",
             '{"type":"waypoints","altitude_m":5,"waypoints":[{"position":[X,0,-5],"speed":1}]}'),
            ("controller q_pos", "PUT", "/api/controller", '{"weights":{"q_pos":X}}'),
            ("controller margin", "PUT", "/api/controller", '{"avoidance_params":{"margin":X}}'),
            ("controller horizon", "PUT", "/api/controller", '{"horizon":X}'),
            ("controller a_max", "PUT", "/api/controller", '{"limits":{"a_max":X}}'),
            ("controller trust_region", "PUT", "/api/controller",
             '{"avoidance_params":{"trust_region":X}}'),
            ("obstacle radius", "POST", "/api/obstacles",
             '{"kind":"cylinder","center":[700,700],"radius":X}'),
            ("obstacle center", "POST", "/api/obstacles",
             '{"kind":"cylinder","center":[X,700],"radius":1}'),
            ("fleet takeoff altitude_m", "POST", "/api/fleet/takeoff", '{"altitude_m":X}'),
            ("replay speed (start)", "POST", "/api/replay", '{"name":"x.tlog","speed":X}'),
            ("replay speed (set)", "PUT", "/api/replay", '{"speed":X}'),
            ("replay seek", "POST", "/api/replay/seek", '{"position_s":X}'),
        ]

    async def item2(self) -> Row:
        ctl0 = (await self.c.get("/api/controller")).json()
        statuses: Counter[int] = Counter()
        bad_body: list[str] = []
        accepted: list[str] = []
        n = 0
        for name, method, path, tmpl in self.bad_bodies():
            for x in BAD_NUMBERS:
                r = await self.send_json_text(method, path, tmpl.replace("X", x))
                n += 1
                statuses[r.status_code] += 1
                if r.status_code < 400:
                    accepted.append(f"{name}={x}")
                if not strict_json(r.text) or len(r.content) > 4096:
                    bad_body.append(f"{name}={x}")
        long = "a" * 296 + ".tlog"
        for method, path, body in (("POST", "/api/replay", json.dumps({"name": long})),
                                   ("GET", f"/api/recordings/{long}", ""),
                                   ("GET", f"/api/recordings/{long}/events", "")):
            r = await (self.send_json_text(method, path, body) if body
                       else self.c.request(method, path))
            n += 1
            statuses[r.status_code] += 1
        ctl1 = (await self.c.get("/api/controller")).json()
        tr0 = ctl0.get("avoidance_params", {}).get("trust_region")
        tr1 = ctl1.get("avoidance_params", {}).get("trust_region")
        n500 = sum(v for k, v in statuses.items() if k >= 500)
        ok = n500 == 0 and not accepted and not bad_body and tr0 == tr1
        return Row(2, "NaN/Infinity/-Infinity/1e400/1e308 in 14 fields; 300-char recording "
                   "name (replay, recording, events)", f"{n} requests",
                   f"statuses {dict(sorted(statuses.items()))}; accepted {accepted or 'none'}; "
                   f"non-JSON or >4 kB error bodies {bad_body or 'none'}; trust_region "
                   f"{tr0}->{tr1}", f"{n500} responses >= 500", ok)

    async def item3(self, counts: tuple[int, ...] = (2_000, 10_000), watch_s: float = 20.0
                    ) -> list[Row]:
        rows = []
        stored0 = len((await self.c.get("/api/obstacles")).json()["obstacles"])
        added = 0
        for n in counts:
            t0 = time.monotonic()
            await add_obstacles(self.c, n - added, 1000.0)
            add_s = time.monotonic() - t0
            added = n
            state = await self.ensure_flying()
            w0 = time.monotonic()
            await asyncio.sleep(watch_s)
            fr = self.m.since(w0)
            p = summary(periods_ms(fr))
            lost = sum(1 for e in self.m.events_since(w0) if e.get("kind") == "link_lost")
            states = Counter(f["mission"] for f in fr)
            no = not_offboard(fr, self.fleet_ids)
            stored = len((await self.c.get("/api/obstacles")).json()["obstacles"])
            ok = p["p95"] is not None and p["p95"] <= 105 and no == 0 and lost == 0
            rows.append(Row(3, f"{n:,} obstacles 1-1.5 km away (added over HTTP in "
                            f"{add_s:.0f} s), {watch_s:.0f} s watched", f"{stored:,} stored "
                            f"(case2's {stored0})",
                            f"mission {dict(states)} (was {state}); frames not all OFFBOARD "
                            f"{no}/{len(fr)}; lost events {lost}",
                            f"tick period median/p95/p99/max {fmt(p)}", ok))
        return rows

    async def raw_post(self, method: str, path: str, body: bytes, chunked: bool = False
                       ) -> tuple[int | str, bytes]:
        """Send a big body as a plain HTTP/1.1 client would, reading the answer while sending:
        a server that refuses early (413) may close before the body is through."""
        reader, writer = await asyncio.open_connection("127.0.0.1", self.http_port)
        head = (f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                "Content-Type: application/json\r\nConnection: close\r\n")
        head += ("Transfer-Encoding: chunked\r\n\r\n" if chunked
                 else f"Content-Length: {len(body)}\r\n\r\n")
        answer = asyncio.create_task(reader.read())

        async def send() -> None:
            with contextlib.suppress(ConnectionError):
                writer.write(head.encode())
                for i in range(0, len(body), 65536):
                    part = body[i:i + 65536]
                    writer.write(f"{len(part):x}\r\n".encode() + part + b"\r\n" if chunked
                                 else part)
                    await writer.drain()
                    if answer.done():
                        return
                if chunked:
                    writer.write(b"0\r\n\r\n")
                await writer.drain()

        sender = asyncio.create_task(send())
        try:
            raw = await asyncio.wait_for(answer, 60)
        except (ConnectionError, TimeoutError) as exc:
            raw = f"{type(exc).__name__}".encode()
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError):
                await sender
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()
        head_b, _, resp_body = raw.partition(b"\r\n\r\n")
        try:
            status: int | str = int(head_b.split(b" ", 2)[1])
        except (IndexError, ValueError):
            status = head_b[:40].decode(errors="replace") or "no answer"
        return status, resp_body

    async def item4(self) -> list[Row]:
        wps = ",".join(f'{{"position":[{i % 100}.123456,{i % 37}.654321,-5.0],"speed":1.5}}'
                       for i in range(200_000))
        big_mission = ('{"type":"waypoints","altitude_m":5,"waypoints":[' + wps + "]}").encode()
        verts = ",".join(f"[{700 + math.cos(i) * 10:.9f},{700 + math.sin(i) * 10:.9f}]"
                         for i in range(250_000))
        big_prism = ('{"kind":"prism","vertices":[' + verts + "]}").encode()
        big_string = ('{"kind":"cylinder","center":[700,700],"radius":"' + "a" * 10_000_000
                      + '"}').encode()
        rows = []
        for label, method, path, body, chunked in (
                ("PUT /api/mission 200k waypoints", "PUT", "/api/mission", big_mission, False),
                ("same, chunked (no Content-Length)", "PUT", "/api/mission", big_mission, True),
                ("POST /api/obstacles 250k-vertex prism", "POST", "/api/obstacles", big_prism,
                 False),
                ("POST /api/obstacles 10 MB string as radius", "POST", "/api/obstacles",
                 big_string, False)):
            await asyncio.sleep(1.0)
            w0 = time.monotonic()
            status, resp = await self.raw_post(method, path, body, chunked)
            took = time.monotonic() - w0
            await asyncio.sleep(1.0)
            fr = self.m.since(w0 - 0.5)
            p = summary(periods_ms(fr))
            ok = status == 413 and len(resp) < 4096 and (p["max"] or 1e9) < 400
            rows.append(Row(4, label, f"1 body of {len(body) / 1e6:.1f} MB",
                            f"{status} after {took:.2f} s, {len(resp)} bytes back: "
                            f"{resp[:100].decode(errors='replace')!r}",
                            f"max tick period during {p['max']:.0f} ms" if p["max"]
                            else "no ticks", ok))
        return rows

    def fuzz_frames(self, n: int, rng: random.Random, forged: bool = False) -> list[bytes]:
        """Fuzz: random system/component ids and fields. ``forged``: instead, well-formed PX4
        quadrotor heartbeats (one identity per system id) for random system ids."""
        class Sink:
            def write(self, b: bytes) -> None:
                pass
        mav = mavlink.MAVLink(Sink())
        out = []
        for i in range(n):
            mav.srcSystem = rng.randrange(256)
            mav.srcComponent = rng.choice((1, 1, 1, rng.randrange(256)))
            k = 3 if forged else i % 3
            if k == 0:
                msg = mavlink.MAVLink_heartbeat_message(
                    rng.randrange(45), rng.randrange(20), rng.randrange(256),
                    rng.randrange(2**32), rng.randrange(9), 3)
            elif k == 1:
                msg = mavlink.MAVLink_global_position_int_message(
                    rng.randrange(2**32), rng.randrange(-900_000_000, 900_000_000),
                    rng.randrange(-1_800_000_000, 1_800_000_000), rng.randrange(-2**31, 2**31),
                    rng.randrange(-2**31, 2**31), rng.randrange(-2**15, 2**15),
                    rng.randrange(-2**15, 2**15), rng.randrange(-2**15, 2**15),
                    rng.randrange(65536))
            elif k == 2:
                msg = mavlink.MAVLink_statustext_message(
                    rng.randrange(8), bytes(rng.randrange(32, 127) for _ in range(50)))
            else:
                msg = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
            buf = bytearray(msg.pack(mav))
            mutation = 0 if forged else rng.randrange(3)
            if mutation == 1:               # bit flips anywhere (mostly bad CRC)
                for _ in range(rng.randrange(1, 4)):
                    buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
            elif mutation == 2:             # truncated / random junk
                buf = buf[:rng.randrange(1, len(buf))] + rng.randbytes(rng.randrange(20))
            out.append(bytes(buf))
        return out

    async def flood(self, n: int, forged: bool) -> Row:
        rng = random.Random(8)
        frames = await asyncio.to_thread(self.fuzz_frames, n, rng, forged)
        f0 = await self.fleet()
        v1 = next(v for v in f0["vehicles"] if v["id"] == 1)
        ids0 = {v["id"] for v in f0["vehicles"]}
        w0 = time.monotonic()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        sent = 0
        try:
            for i in range(0, n, 500):      # ~20k frames/s: paced so the kernel keeps most
                for b in frames[i:i + 500]:
                    with contextlib.suppress(BlockingIOError):
                        sock.sendto(b, ("127.0.0.1", self.vport))
                        sent += 1
                await asyncio.sleep(0.025)
        finally:
            sock.close()
        send_s = time.monotonic() - w0
        await asyncio.sleep(2.0)
        f1 = await self.fleet()
        v1b = next(v for v in f1["vehicles"] if v["id"] == 1)
        phantom = sorted({v["id"] for v in f1["vehicles"]} - ids0)
        ev = Counter(e.get("kind") for e in self.m.events_since(w0))
        fr = self.m.since(w0)
        no = not_offboard(fr, self.fleet_ids)
        integ = (await self.c.get("/api/metrics")).json().get("mavlink", {})
        d_drops = v1b["link"]["drops"] - v1["link"]["drops"]
        ok = not phantom and d_drops < 1000 and no == 0
        what = ("forged flood: well-formed PX4-quadrotor HEARTBEATs (random sysid 0-255, "
                "compid mostly 1) from one address" if forged else
                "fuzzed MAVLink frames (random sysid/compid/fields: HEARTBEAT, "
                "GLOBAL_POSITION_INT, STATUSTEXT; 2/3 bit-flipped or truncated)")
        return Row(5, f"{what} to udp 127.0.0.1:{self.vport} (vehicle 1's port) in "
                   f"{send_s:.1f} s",
                   f"{sent:,} frames sent",
                   f"phantom vehicles {_ids(phantom)}; candidates {len(f1.get('candidates', []))}; "
                   f"events during {dict(ev) or 'none'}; frames not all OFFBOARD {no}/{len(fr)}; "
                   f"bad_crc {integ.get('bad_crc')}, unadmitted_frames "
                   f"{integ.get('unadmitted_frames')}",
                   f"{len(phantom)} phantom; vehicle 1 drops {v1['link']['drops']}->"
                   f"{v1b['link']['drops']}", ok)

    def geo_of(self, fleet: dict[str, Any], ned: list[float], east_extra: float = 0.0
               ) -> tuple[float, float, float]:
        lat0, lon0, alt0 = fleet["origin"]
        n, e, d = ned[0], ned[1] + east_extra, ned[2]
        lat = lat0 + math.degrees(n / 6_378_137.0)
        lon = lon0 + math.degrees(e / (6_378_137.0 * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - d

    async def item6(self) -> Row:
        f0 = await self.fleet()
        v1 = next(v for v in f0["vehicles"] if v["id"] == 1)
        lat, lon, alt = self.geo_of(f0, v1["position"], east_extra=128.0)
        sent = 0

        class Sink:
            def write(self, b: bytes) -> None:
                pass
        mav = mavlink.MAVLink(Sink(), srcSystem=1, srcComponent=1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        w0 = time.monotonic()
        dist_max = 0.0
        try:
            for i in range(40):             # 4 s at 10 Hz, heartbeat at 2 Hz
                if i % 5 == 0:
                    sock.sendto(mavlink.MAVLink_heartbeat_message(
                        MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, 157, 393216, 4, 3).pack(mav),
                        ("127.0.0.1", self.vport))
                    sent += 1
                sock.sendto(mavlink.MAVLink_global_position_int_message(
                    int(time.monotonic() * 1e3) % 2**32, int(lat * 1e7), int(lon * 1e7),
                    int(alt * 1e3), int(-v1["position"][2] * 1e3), 0, 0, 0, 0).pack(mav),
                    ("127.0.0.1", self.vport))
                sent += 1
                await asyncio.sleep(0.1)
        finally:
            sock.close()
        await asyncio.sleep(0.5)
        fr = self.m.since(w0)
        for a, b in itertools.pairwise(fr):
            pa, pb = a["pos"].get(1), b["pos"].get(1)
            if pa and pb:
                dist_max = max(dist_max, math.dist(pa[:2], pb[:2]))
        f1 = await self.fleet()
        v1b = next(v for v in f1["vehicles"] if v["id"] == 1)
        ev = Counter(e.get("kind") for e in self.m.events_since(w0))
        integ = (await self.c.get("/api/metrics")).json().get("mavlink", {})
        ok = dist_max < 5 and not v1b["suspect"] and v1b["rejected_fixes"] == v1["rejected_fixes"]
        return Row(6, "GLOBAL_POSITION_INT claiming sysid 1, 128 m east of vehicle 1, with "
                   "PX4 quad heartbeats, from another UDP port to vehicle 1's port",
                   f"{sent} frames over 4 s",
                   f"ignored by address admission: duplicate_sysid {integ.get('duplicate_sysid')},"
                   f" events {dict(ev) or 'none'}; vehicle 1 suspect {v1b['suspect']}, "
                   f"rejected_fixes {v1b['rejected_fixes']}",
                   f"largest vehicle-1 jump between frames {dist_max:.2f} m", ok)

    async def item7(self) -> Row:
        f0 = await self.fleet()
        v1 = next(v for v in f0["vehicles"] if v["id"] == 1)
        lat, lon, alt = self.geo_of(f0, v1["position"], east_extra=1.5)
        lat0, lon0, alt0 = f0["origin"]

        class Sink:
            def write(self, b: bytes) -> None:
                pass
        mav = mavlink.MAVLink(Sink(), srcSystem=9, srcComponent=1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        stop = asyncio.Event()

        async def foreign() -> None:
            i = 0
            while not stop.is_set():
                if i % 5 == 0:
                    # armed, OFFBOARD-looking PX4 quad: a vehicle someone else flies
                    sock.sendto(mavlink.MAVLink_heartbeat_message(
                        MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, 157, 393216, 4, 3).pack(mav),
                        ("127.0.0.1", self.vport))
                    # and a home, so it looks ready to fly (it never answers a command)
                    sock.sendto(mavlink.MAVLink_home_position_message(
                        int(lat0 * 1e7), int(lon0 * 1e7), int(alt0 * 1e3), 0, 0, 0,
                        [1, 0, 0, 0], 0, 0, 0).pack(mav), ("127.0.0.1", self.vport))
                sock.sendto(mavlink.MAVLink_global_position_int_message(
                    int(time.monotonic() * 1e3) % 2**32, int(lat * 1e7), int(lon * 1e7),
                    int(alt * 1e3), int(-v1["position"][2] * 1e3), 0, 0, 0, 0).pack(mav),
                    ("127.0.0.1", self.vport))
                i += 1
                await asyncio.sleep(0.1)

        task = asyncio.create_task(foreign())
        w0 = time.monotonic()
        try:
            await asyncio.sleep(6.0)
            fr = self.m.since(w0)
            f1 = await self.fleet()
            v9 = next((v for v in f1["vehicles"] if v["id"] == 9), None)
            vehicle_obstacle = sum(1 for f in fr if f["sources"].get("vehicle"))
            d_min = min((math.dist(f["pos"][i], f["pos"][9]) for f in fr for i in (1, 2, 3, 4)
                         if f["pos"].get(i) and f["pos"].get(9)), default=math.nan)
            # a later mission start: wait for the flight to end, then start again
            end = await self.wait_state(("holding", "completed", "aborted"), 60.0)
            r = await self.c.post("/api/mission/start")
            t_start = time.monotonic()
            after = await self.wait_state(("taking_off", "flying", "aborted", "holding"), 90.0)
            t_start = time.monotonic() - t_start
            body = (await self.c.get("/api/mission")).json()
            fr_all = self.m.since(w0)
        finally:
            stop.set()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            sock.close()
        excluded = body.get("excluded", {})
        states = list(dict.fromkeys(f["mission"] for f in fr_all))
        ok = (v9 is not None and vehicle_obstacle > 0 and "9" in excluded
              and after != "aborted")
        return Row(7, "unknown sysid 9 (PX4 quad heartbeats, HOME_POSITION, fixes at 10 Hz; "
                   "answers no command) 1.5 m east of vehicle 1 mid-flight, then a mission start",
                   "6 s watched + 1 start",
                   f"in /api/fleet {v9 is not None} (foreign {v9 and v9['foreign']}); "
                   f"frames with a 'vehicle' obstacle {vehicle_obstacle}/{len(fr)}; start from "
                   f"{end}: {r.status_code} -> {after} after {t_start:.0f} s (states {states}), "
                   f"excluded {excluded}, "
                   f"controlled {body.get('controlled')}",
                   f"min distance fleet - 9 {d_min:.2f} m (9 static, 1.5 m from vehicle 1 at "
                   f"its start)", ok)

    async def item8(self) -> list[Row]:
        rng = random.Random(8)
        (self.record_dir / "random.tlog").write_bytes(rng.randbytes(100_000))
        (self.record_dir / "text.tlog").write_text("this is not a telemetry log\n" * 200)
        (self.record_dir / "empty.tlog").write_bytes(b"")
        rows = []
        for name in ("random.tlog", "text.tlog", "empty.tlog"):
            r = await self.c.post("/api/replay", json={"name": name})
            if r.status_code == 200:
                await self.c.post("/api/replay/stop")
            try:
                reason = r.json()["detail"]
            except (ValueError, KeyError):
                reason = r.text[:120]
            if isinstance(reason, list) and reason and isinstance(reason[0], dict):
                reason = reason[0].get("msg", reason[0])
            reason = reason[:150] if isinstance(reason, str) else json.dumps(reason)[:150]
            rows.append(Row(8, f"POST /api/replay of {name}", "1",
                            f"{r.status_code}: {reason}", f"status {r.status_code}",
                            r.status_code == 422))
        # a second service on the same HTTP port: must fail without leaving files
        with tempfile.TemporaryDirectory() as rec2:
            cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(self.http_port),
                   "--connect", "udpin://127.0.0.1:0", "--record-dir", rec2]
            p = await asyncio.create_subprocess_exec(
                *cmd, cwd=_ROOT, env=env(), stdout=asyncio.subprocess.DEVNULL,
                stderr=asyncio.subprocess.PIPE)
            try:
                _, err = await asyncio.wait_for(p.communicate(), 40)
                rc: int | str | None = p.returncode
            except TimeoutError:
                p.kill()
                await p.wait()
                rc, err = "still running after 40 s (killed)", b""
            files = sorted(os.listdir(rec2))
            last = err.decode(errors="replace").strip().splitlines()[-1:] or [""]
            rows.append(Row(8, f"second serve on busy port {self.http_port}", "1 start",
                            f"exit {rc}: {last[0][:110]}",
                            f"{len(files)} files in --record-dir {files or ''}",
                            not files and rc not in (0, None)))
        return rows

    async def item9(self, duration_s: float = 20.0, rps: int = 200) -> Row:
        await self.ensure_flying()
        rss0 = self.rss_kb()
        m0 = (await self.c.get("/api/metrics")).json()
        stop = asyncio.Event()
        ws_url = self.base.replace("http", "ws") + "/ws"
        readers_frames = [0] * 40

        async def reader(i: int) -> None:
            with contextlib.suppress(Exception):
                async with websockets.connect(ws_url, max_size=None) as ws:
                    while not stop.is_set():
                        with contextlib.suppress(TimeoutError):
                            await asyncio.wait_for(ws.recv(), 1.0)
                            readers_frames[i] += 1

        def sleeper() -> socket.socket:
            # a client that completes the upgrade and then never reads a byte
            s = socket.create_connection(("127.0.0.1", self.http_port))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.sendall(b"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                      b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                      b"Sec-WebSocket-Version: 13\r\n\r\n")
            return s

        sleepers = [sleeper() for _ in range(10)]
        readers = [asyncio.create_task(reader(i)) for i in range(40)]
        statuses: Counter[int | str] = Counter()
        lat: list[float] = []

        async def one() -> None:
            t = time.monotonic()
            try:
                r = await self.c.get("/api/fleet")
                statuses[r.status_code] += 1
            except httpx.HTTPError as exc:
                statuses[type(exc).__name__] += 1
            lat.append((time.monotonic() - t) * 1e3)

        await asyncio.sleep(1.0)
        w0 = time.monotonic()
        cpu0, own0 = self.cpu_s(), time.process_time()
        tick0 = (await self.c.get("/api/metrics")).json()["ticks"]
        pending: set[asyncio.Task[None]] = set()
        for k in range(int(duration_s * rps)):
            target = w0 + k / rps
            await asyncio.sleep(max(0.0, target - time.monotonic()))
            t = asyncio.create_task(one())
            pending.add(t)
            t.add_done_callback(pending.discard)
        w1 = time.monotonic()
        cpu = (self.cpu_s() - cpu0) / (w1 - w0)
        own = (time.process_time() - own0) / (w1 - w0)
        tick1 = (await self.c.get("/api/metrics")).json()["ticks"]
        await asyncio.wait_for(asyncio.gather(*pending, return_exceptions=True), 30)
        stop.set()
        await asyncio.gather(*readers, return_exceptions=True)
        for s in sleepers:
            s.close()
        await asyncio.sleep(2.0)
        rss1 = self.rss_kb()
        m1 = (await self.c.get("/api/metrics")).json()
        fr = self.m.since(w0, w1)
        p = summary(periods_ms(fr))
        hz = (tick1 - tick0) / (w1 - w0)
        lq = summary(lat)
        no = not_offboard(fr, self.fleet_ids)
        ok = hz > 9.0 and no == 0 and rss1 - rss0 < 50_000
        return Row(9, f"50 WebSocket clients (10 never reading) + {rps} req/s GET /api/fleet "
                   f"for {duration_s:.0f} s", f"{sum(statuses.values()):,} requests",
                   f"statuses {dict(statuses)}; GET latency median/p99 {lq['median']:.0f}/"
                   f"{lq['p99']:.0f} ms; frames not all OFFBOARD {no}/{len(fr)}; skipped ticks "
                   f"{m1['skipped_ticks'] - m0['skipped_ticks']}; tick period {fmt(p)}; CPU: "
                   f"service {cpu:.0%}, this load generator {own:.0%} of a core",
                   f"tick {hz:.1f} Hz; RSS {rss0 / 1024:.0f} -> {rss1 / 1024:.0f} MB", ok)


def _ids(ids: list[int]) -> str:
    if len(ids) <= 8:
        return str(ids) if ids else "none"
    return f"{len(ids)} ({', '.join(map(str, ids[:5]))}, ... {ids[-1]})"


def env(root: str = _ROOT) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}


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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=8113)
    ap.add_argument("--stub-base-port", type=int, default=16300)
    ap.add_argument("--only", type=lambda s: [int(x) for x in s.split(",")],
                    default=list(range(1, 10)), help="items to run, e.g. 1,2,5")
    ap.add_argument("--budget-s", type=float, default=600.0, help="the run stops after this")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--service-root", default=_ROOT,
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
