"""MAVLink attacks (items 5-7): fuzzed and forged frame floods on a vehicle's link, a forged
vehicle far from the fleet and a foreign one flying into it."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import random
import socket
import time
from collections import Counter

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bench.attack.common import (
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_QUADROTOR,
    AttackBase,
    Row,
    id_list,
    not_offboard,
)


class MavlinkAttacks(AttackBase):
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
                   f"phantom vehicles {id_list(phantom)}; "
                   f"candidates {len(f1.get('candidates', []))}; "
                   f"events during {dict(ev) or 'none'}; frames not all OFFBOARD {no}/{len(fr)}; "
                   f"bad_crc {integ.get('bad_crc')}, unadmitted_frames "
                   f"{integ.get('unadmitted_frames')}",
                   f"{len(phantom)} phantom; vehicle 1 drops {v1['link']['drops']}->"
                   f"{v1b['link']['drops']}", ok)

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
