"""Admission: a system id joins the fleet only once it has proved to be a vehicle; fuzzed and
forged traffic is counted per source address and never charged to a vehicle (issue 8)."""

import asyncio
import os
import random
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest
from fake_vehicle import FakeVehicle
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import Bridge, BridgeConfig
from mavlink_bridge.admission import Admission, AdmissionPolicy, heartbeat_problem
from mavlink_bridge.clock import ManualClock
from mavlink_bridge.codec import _FAST, CRC_EXTRA, _crc16

ORIGIN = (47.397742, 8.545594, 488.0)
VEHICLE_ADDR = ("127.0.0.1", 40001)
FUZZ_ADDR = ("127.0.0.1", 40002)
_IDS = sorted(CRC_EXTRA)
_HB = mavlink.MAVLink_heartbeat_message


def _frame(msgid: int, sysid: int, compid: int, seq: int, payload: bytes) -> bytes:
    hdr = bytes((0xFD, len(payload), 0, 0, seq & 0xFF, sysid, compid,
                 msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
    crc = _crc16(bytes((CRC_EXTRA[msgid],)), _crc16(hdr[1:] + payload))
    return hdr + payload + bytes((crc & 0xFF, crc >> 8))


def fuzz_frames(n: int, seed: int = 1) -> list[bytes]:
    """``n`` frames with valid CRCs and random everything else: message ids of the dialect with
    random payloads, a third of them HEARTBEATs with random type/autopilot/mode fields, random
    system and component ids (vehicle 1's among them) and random sequence numbers."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        msgid = 0 if rng.random() < 0.33 else rng.choice(_IDS)
        entry = _FAST.get(msgid)
        size = entry[3] if entry else rng.randint(1, 60)
        payload = rng.randbytes(size)
        sysid = 1 if rng.random() < 0.1 else rng.randint(0, 255)
        compid = rng.choice((1, 1, rng.randint(0, 255)))
        out.append(_frame(msgid, sysid, compid, rng.randint(0, 255), payload))
    return out


def _vehicle_frames(sysid: int = 1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)

    def pack(msg) -> bytes:
        raw = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return bytes(raw)
    return pack


def _heartbeat(mav_type: int = mavlink.MAV_TYPE_QUADROTOR, autopilot: int = 12) -> object:
    return _HB(mav_type, autopilot, 0, 0, 3, 3)


# --- the policy --------------------------------------------------------------------------------
def test_three_heartbeats_over_one_second_from_one_address() -> None:
    a = Admission(AdmissionPolicy(3, 1.0))
    hb = _heartbeat()
    assert not a.heartbeat("A", 1, 1, hb, 0.0)
    assert not a.heartbeat("A", 1, 1, hb, 0.4)
    assert not a.heartbeat("A", 1, 1, hb, 0.8)        # 3 heartbeats, but only 0.8 s
    assert a.heartbeat("A", 1, 1, hb, 1.0)
    b = Admission(AdmissionPolicy(3, 1.0))
    assert not b.heartbeat("A", 2, 1, hb, 0.0)
    assert not b.heartbeat("B", 2, 1, hb, 0.6)         # another address does not add up
    assert not b.heartbeat("A", 2, 1, hb, 1.2)         # 2 from A
    assert b.heartbeat("A", 2, 1, hb, 1.3)


def test_a_heartbeat_flood_of_forged_vehicles_admits_none() -> None:
    """Well-formed PX4 quadrotor heartbeats for every system id, 80 per id and second from one
    address (what a forging script sends): faster than any autopilot heartbeats, so none joins;
    the same ids at the autopilots' 1 Hz would (that is a router forwarding a real fleet)."""
    a = Admission(AdmissionPolicy(3, 1.0))
    hb = _heartbeat()
    admitted = set()
    for k in range(160):                         # 2 s of flood
        for sysid in range(1, 255):
            if a.heartbeat("A", sysid, 1, hb, k / 80.0):
                admitted.add(sysid)
    assert not admitted
    assert a.sources()["A"]["rejected"]["rate"] > 0
    real = Admission(AdmissionPolicy(3, 1.0))
    assert [real.heartbeat("R", 7, 1, hb, t) for t in (10.0, 10.05, 11.0)] == [
        False, False, True]                      # a duplicate on the way does not keep it out


def test_a_change_of_vehicle_kind_starts_over() -> None:
    a = Admission(AdmissionPolicy(3, 1.0))
    assert not a.heartbeat("A", 1, 1, _heartbeat(2), 0.0)
    assert not a.heartbeat("A", 1, 1, _heartbeat(13), 0.5)
    assert not a.heartbeat("A", 1, 1, _heartbeat(2), 1.0)
    assert not a.heartbeat("A", 1, 1, _heartbeat(2), 1.5)
    assert a.heartbeat("A", 1, 1, _heartbeat(2), 2.0)


@pytest.mark.parametrize("sysid, compid, hb, why", [
    (0, 1, _heartbeat(), "system_id"),
    (255, 1, _heartbeat(), "system_id"),
    (3, 154, _heartbeat(), "component"),
    (3, 1, _heartbeat(mavlink.MAV_TYPE_GCS), "mav_type"),
    (3, 1, _heartbeat(mavlink.MAV_TYPE_GIMBAL), "mav_type"),
    (3, 1, _heartbeat(mavlink.MAV_TYPE_ONBOARD_CONTROLLER), "mav_type"),
    (3, 1, _heartbeat(mavlink.MAV_TYPE_ADSB), "mav_type"),
    (3, 1, _heartbeat(mavlink.MAV_TYPE_CAMERA), "mav_type"),
    (3, 1, _heartbeat(autopilot=mavlink.MAV_AUTOPILOT_INVALID), "autopilot"),
    (3, 1, _heartbeat(autopilot=200), "autopilot"),
])
def test_non_vehicles_are_refused_with_a_reason(sysid, compid, hb, why) -> None:
    assert heartbeat_problem(sysid, compid, hb) == why
    a = Admission(AdmissionPolicy(1, 0.0))
    assert not a.heartbeat("A", sysid, compid, hb, 0.0)
    assert a.sources()["A"]["rejected"] == {why: 1}


# --- the bridge ----------------------------------------------------------------------------------
def _bridge(clock: ManualClock, **kw) -> Bridge:
    return Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), origin=ORIGIN, **kw), clock=clock)


def _admit_vehicle(bridge: Bridge, clock: ManualClock, pack, addr=VEHICLE_ADDR) -> None:
    link = bridge.links[0]
    for _ in range(3):
        link.transport.on_data(pack(_heartbeat()), addr)
        clock.advance(0.5)
    assert 1 in bridge.vehicles


async def test_one_heartbeat_does_not_make_a_vehicle() -> None:
    clock = ManualClock()
    b = _bridge(clock)
    pack = _vehicle_frames(7)
    deliver = b.links[0].transport.on_data       # a datagram from VEHICLE_ADDR
    deliver(pack(_heartbeat()), VEHICLE_ADDR)
    deliver(pack(mavlink.MAVLink_statustext_message(2, b"spoofed")), VEHICLE_ADDR)
    assert 7 not in b.vehicles
    st = b.stats()
    assert st.unadmitted_frames == 2
    assert st.sources[str(("udpin://127.0.0.1:0", VEHICLE_ADDR))]["heartbeats"] == 1
    assert [c["sysid"] for c in st.candidates] == [7]
    await b.stop()


async def test_fuzz_1e5_frames_make_no_phantom_vehicle() -> None:
    clock = ManualClock()
    b = _bridge(clock)
    events = b.subscribe(maxsize=100_000)
    pack = _vehicle_frames(1)
    _admit_vehicle(b, clock, pack)
    link = b.links[0]
    frames = fuzz_frames(100_000)
    for i, raw in enumerate(frames):
        link.transport.on_data(raw, FUZZ_ADDR)
        clock.advance(0.001)     # 100 s of fuzz: plenty of time for "3 heartbeats over 1 s"
        if i % 1000 == 0:     # the real vehicle keeps talking, in sequence
            link.transport.on_data(pack(_heartbeat()), VEHICLE_ADDR)
    assert list(b.vehicles) == [1]
    v1 = b.vehicles[1]
    assert v1.drops == 0
    assert v1.autopilot == "px4"
    kinds = []
    while not events.empty():
        ev = events.get_nowait()
        kinds.append((ev.kind, ev.sysid))
    assert [k for k in kinds if k[0] != "packet_error" and k != ("vehicle_found", 1)
            and k[0] != "duplicate_sysid"] == []
    st = b.stats()
    fuzz_source = st.sources[str(("udpin://127.0.0.1:0", FUZZ_ADDR))]
    assert fuzz_source["frames"] > 80_000     # counted against the address, not a vehicle
    assert st.unadmitted_frames >= fuzz_source["frames"]
    assert st.total.drops == 0                # gaps of unknown streams are no one's drops
    await b.stop()


async def test_frames_claiming_a_vehicles_id_from_elsewhere_do_not_charge_it() -> None:
    clock = ManualClock()
    b = _bridge(clock)
    pack = _vehicle_frames(1)
    _admit_vehicle(b, clock, pack)
    spoof = _vehicle_frames(1)
    for i in range(2000):
        spoof(_heartbeat())
        if i % 2:   # every other sequence number skipped: 1000 "drops" if charged to vehicle 1
            b.links[0].transport.on_data(spoof(_heartbeat()), FUZZ_ADDR)
    assert b.vehicles[1].drops == 0
    assert b.vehicles[1].packets_in == 1   # the admitting heartbeat; candidates' not charged
    assert b.stats().total.duplicate_sysid == 1000
    await b.stop()


async def test_heartbeat_naming_another_kind_of_vehicle_is_ignored() -> None:
    clock = ManualClock()
    b = _bridge(clock)
    events = b.subscribe()
    pack = _vehicle_frames(1)
    _admit_vehicle(b, clock, pack)
    mode = b.vehicles[1].mode
    hexarotor = _HB(mavlink.MAV_TYPE_HEXAROTOR, 3, 209, 4, 3, 3)
    b.links[0].transport.on_data(pack(hexarotor), VEHICLE_ADDR)
    assert b.vehicles[1].autopilot == "px4" and b.vehicles[1].mode == mode
    assert not b.vehicles[1].armed
    assert b.stats().inconsistent_heartbeats == 1
    assert [e.kind for e in _drain(events)] == ["vehicle_found"]
    await b.stop()


def _drain(q: asyncio.Queue) -> list:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


async def test_pinned_fleet_marks_others_foreign() -> None:
    clock = ManualClock()
    b = _bridge(clock, vehicles=(2, 3))
    _admit_vehicle(b, clock, _vehicle_frames(1))
    assert b.vehicles[1].foreign
    with pytest.raises(ValueError, match="vehicles"):
        BridgeConfig(links=("udpin://127.0.0.1:0",), vehicles=(0, 1))
    await b.stop()


async def test_fuzz_over_udp_makes_no_phantom_vehicle() -> None:
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), origin=ORIGIN,
                                   time_scale=5.0)) as b:
        port = b.links[0].transport.local_address[1]
        fake = await FakeVehicle(1, ("127.0.0.1", port)).open()
        try:
            deadline = time.monotonic() + 10
            while 1 not in b.vehicles:
                assert time.monotonic() < deadline, "vehicle 1 not admitted"
                await asyncio.sleep(0.05)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                for i, raw in enumerate(fuzz_frames(5000, seed=2)):
                    sock.sendto(raw, ("127.0.0.1", port))
                    if i % 200 == 0:
                        await asyncio.sleep(0.05)   # let the bridge read; ~1.3 s of fuzz
                deadline = time.monotonic() + 10
                while b.stats().unadmitted_frames < 4000:
                    assert time.monotonic() < deadline, "fuzz frames not received"
                    await asyncio.sleep(0.05)
            finally:
                sock.close()
            assert list(b.vehicles) == [1]
            assert b.vehicles[1].drops == 0
        finally:
            await fake.close()
