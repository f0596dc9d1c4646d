"""The bridge facade against pymavlink fake vehicles over real UDP: discovery, the common frame,
GCS heartbeats, link loss, duplicate system ids, damaged packets, signing, setpoints."""

import asyncio
import itertools
import math
import os
import time
from collections.abc import AsyncIterator

os.environ.setdefault("MAVLINK20", "1")

import pytest
from conftest import until
from fake_clock import JumpingClock
from fake_vehicle import FakeVehicle
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import (
    Bridge,
    BridgeConfig,
    BridgeError,
    LinkURLError,
    LocalTangentPlane,
    UnknownVehicleError,
)
from mavlink_bridge.clock import ManualClock

ORIGIN = (47.397742, 8.545594, 488.0)
KEY = bytes(range(1, 33))


def _port(bridge: Bridge, i: int = 0) -> int:
    return bridge.links[i].transport.local_address[1]


_OPEN: list[FakeVehicle] = []


@pytest.fixture(autouse=True)
async def _close_fakes() -> AsyncIterator[None]:
    yield
    while _OPEN:
        await _OPEN.pop().close()


@pytest.fixture
async def bridge() -> AsyncIterator[Bridge]:
    # The real clock, which a test may jump forward (fake_clock.JumpingClock).
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), origin=ORIGIN,
                                   heartbeat_timeout_s=0.6, command_timeout_s=0.1,
                                   command_retries=0, timesync_hz=0),
                      clock=JumpingClock()) as b:
        # No TIMESYNC requests here: these tests count exactly what goes out (test_clock and
        # test_bridge_stub cover the round trips).
        yield b


async def _open(sysid: int, port: int, **kw) -> FakeVehicle:
    fake = await FakeVehicle(sysid, ("127.0.0.1", port), **kw).open()
    _OPEN.append(fake)
    return fake


async def _fake(bridge: Bridge, sysid: int, **kw) -> FakeVehicle:
    fake = await _open(sysid, _port(bridge), **kw)
    await until(lambda: sysid in bridge.vehicles)
    return fake


def test_config_is_validated() -> None:
    with pytest.raises(LinkURLError, match="unknown scheme"):
        BridgeConfig(links=("udp://1.2.3.4:5",))
    with pytest.raises(LinkURLError, match="at least one"):
        BridgeConfig(links=())
    with pytest.raises(ValueError, match="heartbeat_timeout_s"):
        BridgeConfig(links=("udpin://127.0.0.1:0",), heartbeat_timeout_s=0)
    with pytest.raises(ValueError, match="32 bytes"):
        BridgeConfig(links=("udpin://127.0.0.1:0",), signing_key=b"x")
    with pytest.raises(ValueError, match="origin"):
        BridgeConfig(links=("udpin://127.0.0.1:0",), origin=(100.0, 0.0, 0.0))


async def test_vehicle_state_in_fleet_frame(bridge: Bridge) -> None:
    fake = await _fake(bridge, 4)
    events = bridge.subscribe()
    plane = LocalTangentPlane.from_origin(ORIGIN)
    lat, lon, alt = plane.to_geodetic(12.0, -7.5, -20.0)
    fake.global_position(lat, lon, alt, rel=20.0, v=(1.5, -0.5, 0.25), t_ms=1000)
    fake.send(mavlink.MAVLink_local_position_ned_message(1000, 2.0, -17.5, -20.0, 1.5, -0.5, 0.25))
    fake.send(mavlink.MAVLink_extended_sys_state_message(0, 2))
    fake.send(mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 15800, 0, 77, 0, 0, 0, 0, 0, 0))
    fake.custom_mode = 6 << 16
    fake.base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    await until(lambda: bridge.vehicles[4].armed and bridge.vehicles[4].battery_voltage)
    st = bridge.vehicles[4]
    assert st.position == pytest.approx((12.0, -7.5, -20.0), abs=0.01)
    assert st.velocity == pytest.approx((1.5, -0.5, 0.25))
    assert st.relative_alt == pytest.approx(20.0)
    assert (st.autopilot, st.mode, st.armed, st.landed_state) == ("px4", "OFFBOARD", True, "in_air")
    assert st.battery_voltage == pytest.approx(15.8) and st.battery_remaining == 77
    # Local origin = fleet position - local position.
    assert st.local_offset == pytest.approx((10.0, 10.0, 0.0), abs=0.01)
    assert st.heartbeat_age_s < 0.5 and not st.lost
    kinds = set()
    while not events.empty():
        kinds.add(events.get_nowait().kind)
    assert {"mode_changed", "armed_changed"} <= kinds
    # HOME_POSITION gives the offset exactly and takes over.
    hlat, hlon, halt = plane.to_geodetic(30.0, 40.0, 0.0)
    fake.send(mavlink.MAVLink_home_position_message(round(hlat * 1e7), round(hlon * 1e7),
                                                    round(halt * 1000), 0.0, 0.0, 0.0,
                                                    [1, 0, 0, 0], 0, 0, 0))
    await until(lambda: bridge.vehicles[4].home is not None)
    assert bridge.vehicles[4].local_offset == pytest.approx((30.0, 40.0, 0.0), abs=0.01)
    snap = bridge.snapshot()
    with pytest.raises(AttributeError):
        snap[4].armed = False  # type: ignore[misc]


async def test_origin_from_first_position_when_not_configured() -> None:
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",))) as b:
        fake = await _fake(b, 1)
        fake.global_position(46.0, 7.0, 400.0)
        await until(lambda: b.vehicles[1].position is not None)
        assert b.origin == pytest.approx((46.0, 7.0, 400.0))
        assert b.vehicles[1].position == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


async def test_gcs_heartbeat_reaches_every_peer_at_1hz(bridge: Bridge) -> None:
    fakes = [await _fake(bridge, s) for s in (1, 2)]
    await until(lambda: all(len(f.of_type("HEARTBEAT")) >= 3 for f in fakes), 4.0)
    for f in fakes:
        hbs = f.of_type("HEARTBEAT")
        assert (hbs[0].type, hbs[0].autopilot) == (6, 8)
        assert hbs[0].get_srcSystem() == 255 and hbs[0].get_srcComponent() == 190
        # 1 Hz: each gap about a second (wide bounds: a loaded machine delays the loop).
        t = f.arrival_times("HEARTBEAT")
        assert all(0.6 < b - a < 1.6 for a, b in itertools.pairwise(t)), t


async def test_link_lost_and_regained(bridge: Bridge) -> None:
    fake = await _fake(bridge, 3)
    events = bridge.subscribe()
    fake.heartbeats = False
    t0 = time.monotonic()
    ev = await asyncio.wait_for(events.get(), 2.0)
    while ev.kind != "link_lost":
        ev = await asyncio.wait_for(events.get(), 2.0)
    assert ev.sysid == 3 and ev.data["heartbeat_age_s"] >= 0.6
    assert time.monotonic() - t0 < 0.6 + 0.5
    assert bridge.vehicles[3].lost
    fake.heartbeats = True
    ev = await asyncio.wait_for(events.get(), 2.0)
    while ev.kind != "link_regained":
        ev = await asyncio.wait_for(events.get(), 2.0)
    assert not bridge.vehicles[3].lost


async def test_duplicate_system_id_first_keeps_it(bridge: Bridge, caplog) -> None:
    await _fake(bridge, 5)
    events = bridge.subscribe()
    await _open(5, _port(bridge), autopilot=3)
    await until(lambda: bridge.stats().total.duplicate_sysid >= 3)
    assert bridge.vehicles[5].autopilot == "px4"  # the first (PX4) keeps the id
    dup = [e for e in _drain(events) if e.kind == "duplicate_sysid"]
    assert len(dup) == 1 and dup[0].sysid == 5
    assert sum("system id 5 claimed" in r.message for r in caplog.records) == 1


def _drain(q: asyncio.Queue) -> list:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


async def test_damaged_packets_counted_logged_once(bridge: Bridge, caplog) -> None:
    fake = await _fake(bridge, 6)
    events = bridge.subscribe()
    good = fake.global_position(47.0, 8.0, 500.0)
    bad = bytearray(good)
    bad[-2] ^= 0x55
    for _ in range(5):
        fake.send_raw(bytes(bad))
        fake.send_raw(b"\x00\x11garbage\x22")
        unknown = bytearray(good)
        unknown[7:10] = (55555).to_bytes(3, "little")
        fake.send_raw(bytes(unknown))
    fake.send_raw(good)
    await until(lambda: bridge.stats().total.unknown_ids == 5)
    await asyncio.sleep(0.05)
    total = bridge.stats().total
    assert (total.bad_crc, total.parse_errors, total.unknown_ids) == (5, 5, 5)
    warnings = [r.message for r in caplog.records if r.levelname == "WARNING"]
    assert sum("bad CRC" in m for m in warnings) == 1
    assert sum("garbage" in m for m in warnings) == 1
    errs = [e.data["kind"] for e in _drain(events) if e.kind == "packet_error"]
    assert sorted(errs) == ["bad_crc", "parse_errors", "unknown_ids"]
    assert bridge.vehicles[6].position is not None  # valid frames still decode


async def test_sequence_gaps_are_drops(bridge: Bridge) -> None:
    fake = await _fake(bridge, 7)
    fake.heartbeats = False
    await asyncio.sleep(0.05)
    before = bridge.vehicles[7].drops
    fake.mav.seq = (fake.mav.seq + 10) % 256  # ten packets "lost"
    fake.heartbeat()
    await until(lambda: bridge.vehicles[7].drops == before + 10)
    assert bridge.stats().total.drops >= 10


async def test_setpoints_sent_now_and_rate_measured(bridge: Bridge) -> None:
    clock = bridge.clock
    assert isinstance(clock, JumpingClock)
    fake = await _fake(bridge, 8)
    # Let the telemetry requests (the last is REQUEST_MESSAGE) finish: then only setpoints go out.
    await until(lambda: fake.of_type("COMMAND_LONG")
                 and fake.of_type("COMMAND_LONG")[-1].command == 512)
    await asyncio.sleep(0.05)
    out_before, link_out_before = bridge.vehicles[8].packets_out, bridge.stats().total.packets_out
    for _ in range(10):
        bridge.send_acceleration(8, (0.5, -0.25, 0.0))
        await asyncio.sleep(0.02)
    await until(lambda: len(fake.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 10)
    sp = fake.of_type("SET_POSITION_TARGET_LOCAL_NED")[-1]
    assert (sp.type_mask, sp.coordinate_frame, sp.target_system, sp.target_component) == (
        3135, 1, 8, 1)
    assert (sp.afx, sp.afy, sp.afz) == (0.5, -0.25, 0.0)
    assert bridge.vehicles[8].setpoint_rate_hz == pytest.approx(10.0, abs=1.0)
    # Packet counts: per vehicle exactly the setpoints; the link also carries GCS heartbeats.
    st = bridge.vehicles[8]
    assert st.packets_out - out_before == 10
    assert bridge.stats().total.packets_out - link_out_before >= 10
    assert 0 < st.packets_in <= bridge.stats().total.packets_in
    with pytest.raises(ValueError, match="finite"):
        bridge.send_acceleration(8, (math.nan, 0, 0))
    with pytest.raises(UnknownVehicleError):
        bridge.send_acceleration(99, (0, 0, 0))
    await asyncio.sleep(0.05)
    assert len(fake.of_type("SET_POSITION_TARGET_LOCAL_NED")) == 10  # nothing else went out
    clock.jump(1.1)   # the rate window (1 s) passes without another setpoint
    assert bridge.vehicles[8].setpoint_rate_hz == 0.0  # no background re-sender


async def test_position_hold_in_vehicle_local_frame(bridge: Bridge) -> None:
    fake = await _fake(bridge, 9)
    with pytest.raises(BridgeError, match="offset"):
        bridge.send_position_hold(9, (0.0, 0.0, -5.0))
    plane = LocalTangentPlane.from_origin(ORIGIN)
    lat, lon, alt = plane.to_geodetic(100.0, 50.0, -5.0)
    fake.global_position(lat, lon, alt, t_ms=500)
    fake.send(mavlink.MAVLink_local_position_ned_message(500, 0.0, 0.0, -5.0, 0, 0, 0))
    await until(lambda: bridge.vehicles[9].local_offset is not None)
    bridge.send_position_hold(9, (101.0, 52.0, -6.0))
    await until(lambda: fake.of_type("SET_POSITION_TARGET_LOCAL_NED"))
    sp = fake.of_type("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert sp.type_mask == 3576
    # Its local origin sits at fleet (100, 50, 0): the fleet point is (1, 2, -6) locally.
    assert (sp.x, sp.y, sp.z) == pytest.approx((1.0, 2.0, -6.0), abs=0.01)


async def test_signing_two_endpoints_share_a_key_third_has_wrong_key() -> None:
    clock = JumpingClock()
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), signing_key=KEY),
                      clock=clock) as b:
        good = await _open(1, _port(b), signing_key=KEY)
        wrong = await _open(2, _port(b), signing_key=bytes(32))
        plain = await _open(3, _port(b))
        await until(lambda: 1 in b.vehicles)
        # Heartbeats of the other two spanning more than admission's 1 s: they would have
        # joined by now if their frames counted.
        await until(lambda: b.stats().total.signature_rejected >= 6)
        clock.jump(1.0)
        seen = b.stats().total.signature_rejected
        await until(lambda: b.stats().total.signature_rejected >= seen + 4)
        assert list(b.vehicles) == [1]
        assert b.stats().total.signature_rejected >= 6
        out = await b.arm(1)
        assert out.ok
        # What the bridge sent is signed and verifies with the shared key.
        assert good.rx_errors == 0 and good.of_type("HEARTBEAT")
        assert all(m.get_signed() for m in good.received)
        assert not wrong.of_type("COMMAND_LONG")  # nothing sent to an unverified peer
        # Heartbeats go only to peers that sent at least one valid (here: verified) frame.
        assert not plain.of_type("HEARTBEAT") and not wrong.of_type("HEARTBEAT")


async def test_stop_cancels_tasks_and_closes_sockets() -> None:
    b = Bridge(BridgeConfig(links=("udpin://127.0.0.1:0", "udpout://127.0.0.1:9")))

    def running() -> list[str]:
        return sorted(t.get_name() for t in asyncio.all_tasks() if not t.done()
                      and t.get_name() in {"gcs heartbeat", "housekeeping", "timesync"})

    await b.start()
    assert running() == ["gcs heartbeat", "housekeeping", "timesync"]
    await b.stop()
    assert running() == []
    assert all(not link.transport.connected for link in b.links)
    assert b.links[0].transport.local_address is None


async def test_slow_subscriber_loses_oldest_without_blocking() -> None:
    clock = ManualClock()
    bridge = Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), origin=ORIGIN), clock=clock)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def receive(msg) -> None:         # a datagram from vehicle 1, handed to the link
        bridge.links[0].transport.on_data(bytes(msg.pack(mav)), ("127.0.0.1", 40001))
        mav.seq = (mav.seq + 1) & 0xFF

    for _ in range(3):
        receive(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        clock.advance(0.5)
    assert 1 in bridge.vehicles
    q = bridge.subscribe(maxsize=2)
    for i in range(5):
        receive(mavlink.MAVLink_statustext_message(6, str(i).encode()))
    assert [e.data["text"] for e in _drain(q)] == ["3", "4"]
    assert bridge.stats().events_dropped == 3
