"""REST API attacks (items 1-4 and 9): out-of-bounds and malformed bodies, obstacle floods,
oversized and slow bodies, and a read load with idle sockets, against a flying service."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import time
from collections import Counter

import httpx
import websockets

from bench.attack.common import (
    BAD_NUMBERS,
    AttackBase,
    Row,
    fmt,
    not_offboard,
    periods_ms,
    strict_json,
)
from bench.obstacles import add_obstacles, summary


class HttpAttacks(AttackBase):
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
