"""End to end, issue 8 item 4: a forged position fix from a vehicle's own address is detected
(suspect) and not chased by the controller; with signing on, the fleet flies signed and unsigned
or wrongly signed frames are rejected and counted per reason."""

import asyncio
import os
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import httpx
import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.frames import LocalTangentPlane
from service.config import ServiceConfig
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(180)]

TIME_SCALE = 2.0
KEY = bytes(range(7, 39))
MISSION = {"type": "waypoints", "altitude_m": 4.0, "formation": {"spacing_m": 3.0},
           "waypoints": [{"position": [2.0, 2.5, -4.0], "speed": 1.0},
                         {"position": [12.0, 2.5, -4.0], "speed": 1.0}]}


async def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = await pred()
        if got:
            return got
        await asyncio.sleep(0.1)
    raise AssertionError(f"{what} not reached within {timeout_s} s")


async def fleet_ready(c: httpx.AsyncClient, n: int) -> list:
    async def ready():
        vs = (await c.get("/api/fleet")).json()["vehicles"]
        return vs if len(vs) >= n and all(v["position"] is not None for v in vs) else None
    return await wait_for(ready, 30, f"{n} vehicles with a position")


async def state_is(c: httpx.AsyncClient, states: set[str], timeout_s: float) -> dict:
    async def check():
        m = (await c.get("/api/mission")).json()
        assert m["state"] != "aborted", m
        return m if m["state"] in states else None
    return await wait_for(check, timeout_s, f"mission state {states}")


def vehicle_address(bridge, sysid: int):
    """The link ``sysid`` is heard on and its address there (each stub has a link of its own)."""
    (link,) = [lk for lk in bridge.links if lk.name == bridge.vehicles[sysid].link]
    (addr,) = link.peers
    return link, addr


def forged_position(bridge, sysid: int, north_m: float, seq: int,
                    key: bytes | None = None) -> bytes:
    """GLOBAL_POSITION_INT for ``sysid`` ``north_m`` north of where the bridge has it."""
    st = bridge.vehicles[sysid]
    plane = LocalTangentPlane.from_origin(bridge.origin)
    lat, lon, alt = plane.to_geodetic(st.position[0] + north_m, st.position[1], st.position[2])
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.seq = seq & 0xFF
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    msg = mavlink.MAVLink_global_position_int_message(
        0, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), round(-st.position[2] * 1000),
        0, 0, 0, 0)
    return bytes(msg.pack(mav))


async def test_forged_fix_from_the_vehicles_address_is_flagged_and_not_chased(tmp_path: Path):
    cfg = ServiceConfig(time_scale=TIME_SCALE, record_dir=tmp_path, altitude_m=4.0)
    async with running_service(cfg, count=2) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        await fleet_ready(c, 2)
        assert (await c.put("/api/mission", json=MISSION)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200
        await state_is(c, {"flying"}, 90)
        rt = svc.runtime
        inputs: list[tuple[bool, float, tuple]] = []     # (forging?, |u| of vehicle 1, x0 of 1)
        forging = False
        original = rt.loop.on_tick

        def on_tick(report):
            u = report.inputs.get(1)
            st = report.snapshot.get(1)
            if u is not None and st is not None and st.position is not None:
                inputs.append((forging, float(np.linalg.norm(u)), tuple(st.position)))
            original(report)

        rt.loop.on_tick = on_tick
        await asyncio.sleep(2.0 / TIME_SCALE)            # a baseline of normal ticks
        link, addr = vehicle_address(rt.bridge, 1)
        forging = True
        for k in range(20):                              # 1 s of forgeries at 20 Hz
            link.transport.on_data(forged_position(rt.bridge, 1, 128.0, k), addr)
            await asyncio.sleep(0.05 / TIME_SCALE)
        suspect_events = [e for e in rt.recent_events if e["kind"] == "position_suspect"]
        forging = False
        await asyncio.sleep(1.0 / TIME_SCALE)
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        m = (await c.get("/api/mission")).json()
    # Emitted from the frame handler, so with the first forgery: within the 1 s of attack.
    assert suspect_events and suspect_events[0]["vehicle"] == 1, list(rt.recent_events)
    v1 = next(v for v in fleet if v["id"] == 1)
    assert v1["rejected_fixes"] >= 20
    assert m["state"] in ("flying", "holding")
    before = [n for f, n, _ in inputs if not f]
    during = [(n, p) for f, n, p in inputs if f]
    assert before and during
    # Not chased: the controller never saw the forged position and its commands stayed as
    # gentle as before the attack (a chased 128 m jump saturates the a_max box).
    xs = np.array([p for _, p in during])
    assert np.max(np.abs(np.diff(xs[:, 0]))) < 2.0
    assert max(n for n, _ in during) < max(max(before) + 1.0, 2.0)


async def test_signed_fleet_flies_and_unsigned_frames_are_rejected(tmp_path: Path):
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(KEY)
    key_file.chmod(0o600)
    cfg = ServiceConfig(time_scale=TIME_SCALE, record_dir=tmp_path, altitude_m=4.0,
                        signing_key_file=key_file)
    async with running_service(cfg, count=1, stub_overrides={"signing_key": KEY}) as svc, \
            httpx.AsyncClient(base_url=svc.base_url, timeout=10) as c:
        await fleet_ready(c, 1)
        rt = svc.runtime
        link, addr = vehicle_address(rt.bridge, 1)
        before = rt.bridge.vehicles[1].position
        deliver = link.transport.on_data        # as if the datagram came from the vehicle
        deliver(forged_position(rt.bridge, 1, 128.0, 1), addr)                      # unsigned
        deliver(forged_position(rt.bridge, 1, 128.0, 2, bytes(32 * [9])), addr)     # bad key
        metrics = (await c.get("/api/metrics")).json()["mavlink"]
        after = rt.bridge.vehicles[1]
        assert metrics["signature_rejected"]["unsigned"] >= 1
        assert metrics["signature_rejected"]["bad_signature"] >= 1
        assert after.rejected_fixes == 0 and not after.suspect      # never reached the gate
        assert np.linalg.norm(np.subtract(after.position, before)) < 2.0
        # Commands (mode, arm, take-off) and setpoints are signed: the stub obeys them.
        mission = {**MISSION, "formation": {"spacing_m": 3.0}}
        assert (await c.put("/api/mission", json=mission)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200
        await state_is(c, {"flying", "holding"}, 90)


async def test_serve_refuses_a_key_file_others_can_read(tmp_path: Path):
    from service.config import ServiceConfigError
    from service.runtime import Runtime

    key_file = tmp_path / "signing.key"
    key_file.write_text(KEY.hex())
    key_file.chmod(0o644)
    with pytest.raises(ServiceConfigError, match=r"signing_key_file.*readable by other users"):
        Runtime(ServiceConfig(record_dir=tmp_path, signing_key_file=key_file, record=False))


async def test_pinned_fleet_flies_only_the_listed_vehicles(tmp_path: Path):
    cfg = ServiceConfig(time_scale=TIME_SCALE, record_dir=tmp_path, altitude_m=4.0,
                        vehicles=(1,))
    async with running_service(cfg, count=2) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        fleet = await fleet_ready(c, 2)
        assert {v["id"]: v["foreign"] for v in fleet} == {1: False, 2: True}
        assert (await c.put("/api/mission", json=MISSION)).status_code == 200
        assert (await c.post("/api/mission/start")).status_code == 200
        await state_is(c, {"flying", "holding"}, 90)
        assert svc.runtime.mission.sysids == (1,)
        v2 = (await c.get("/api/fleet")).json()["vehicles"][1]
        assert not v2["armed"]
