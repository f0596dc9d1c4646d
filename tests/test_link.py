"""Transports behind the link URLs: udpout, tcp (with reconnect), serial (pty pair) and replay."""

import asyncio
import contextlib
import os
import time
import tty
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import pytest
from conftest import until
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import Bridge, BridgeConfig, LinkError, TlogWriter
from mavlink_bridge.admission import AdmissionPolicy
from mavlink_bridge.replay import ReplayTransport
from mavlink_bridge.serial_port import SerialTransport
from mavlink_bridge.tcp import TcpTransport
from mavlink_bridge.transport import open_transport, register_transport
from mavlink_bridge.udp import UdpInTransport, UdpOutTransport
from mavlink_bridge.url import KINDS, LinkURL, parse_link_url

# These tests check framing over each transport, with one heartbeat; admission is tested in
# tests/test_admission.py.
FIRST_HEARTBEAT = AdmissionPolicy(min_heartbeats=1, min_span_s=0.0)


class Peer:
    """pymavlink encoder/decoder for a vehicle on a stream or datagram."""

    def __init__(self, sysid: int = 1, autopilot: int = 12) -> None:
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self.autopilot = autopilot

    def pack(self, msg) -> bytes:
        raw = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        return raw

    def heartbeat(self) -> bytes:
        return self.pack(mavlink.MAVLink_heartbeat_message(2, self.autopilot, 1, 0, 4, 3))

    def position(self, t_ms: int, lat: float = 47.0) -> bytes:
        return self.pack(mavlink.MAVLink_global_position_int_message(
            t_ms, round(lat * 1e7), 80000000, 500000, 0, 0, 0, 0, 0))

    def parse(self, data: bytes) -> list:
        return self.rx.parse_buffer(data) or []


def test_every_link_kind_opens_the_transport_registered_for_it() -> None:
    # mavlink_bridge.link imports every transport module: each registered its kinds.
    urls = {"udpin": "udpin://127.0.0.1:0", "udpout": "udpout://127.0.0.1:9",
            "tcp": "tcp://127.0.0.1:9", "serial": "serial:///dev/ttyUSB0",
            "replay": "replay:///tmp/x.tlog"}
    assert set(urls) == set(KINDS)
    want = {"udpin": UdpInTransport, "udpout": UdpOutTransport, "tcp": TcpTransport,
            "serial": SerialTransport, "replay": ReplayTransport}
    for kind, url in urls.items():
        assert type(open_transport(parse_link_url(url))) is want[kind]


def test_a_link_kind_is_served_by_one_transport_only() -> None:
    with pytest.raises(ValueError, match="'tcp' already served by"):
        register_transport("tcp")(TcpTransport)


def test_a_kind_without_a_transport_names_the_url_and_the_known_kinds() -> None:
    url = LinkURL("carrier-pigeon://loft", "carrier-pigeon")  # type: ignore[arg-type]
    with pytest.raises(LinkError, match=r"carrier-pigeon://loft: no transport .*udpin"):
        open_transport(url)


async def test_udpout_sends_to_the_vehicle_and_hears_its_replies() -> None:
    peer = Peer(4)
    got: list = []
    loop = asyncio.get_running_loop()

    class Vehicle(asyncio.DatagramProtocol):
        def connection_made(self, transport) -> None:
            self.t = transport

        def datagram_received(self, data, addr) -> None:
            got.extend(peer.parse(data))
            self.t.sendto(peer.heartbeat(), addr)  # answer the GCS where it sent from

    tr, _ = await loop.create_datagram_endpoint(Vehicle, local_addr=("127.0.0.1", 0))
    port = tr.get_extra_info("sockname")[1]
    try:
        async with Bridge(BridgeConfig(links=(f"udpout://127.0.0.1:{port}",))) as b:
            # The GCS speaks first (its heartbeat), the vehicle answers.
            await until(lambda: 4 in b.vehicles)
            assert any(m.get_type() == "HEARTBEAT" and m.type == 6 for m in got)
            assert b.vehicles[4].autopilot == "px4"
    finally:
        tr.close()


async def test_udpin_port_in_use_names_the_url() -> None:
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",))) as a:
        port = a.links[0].transport.local_address[1]
        b = Bridge(BridgeConfig(links=(f"udpin://127.0.0.1:{port}",)))
        with pytest.raises(LinkError, match=f"udpin://127.0.0.1:{port}: cannot listen"):
            await b.start()


async def test_tcp_split_stream_and_reconnect() -> None:
    peer = Peer(6, autopilot=3)
    connections: list[asyncio.StreamWriter] = []
    received = bytearray()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(writer)
        data = peer.heartbeat() + peer.position(1)
        for i in range(len(data)):  # one byte at a time: frames split across reads
            writer.write(data[i:i + 1])
            await writer.drain()
        try:
            while chunk := await reader.read(4096):
                received.extend(chunk)
        except ConnectionError:
            pass

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        async with Bridge(BridgeConfig(links=(f"tcp://127.0.0.1:{port}",),
                                       admission=FIRST_HEARTBEAT)) as b:
            await until(lambda: b.vehicles.get(6) is not None
                         and b.vehicles[6].position is not None)
            assert b.vehicles[6].autopilot == "ardupilot"
            await until(lambda: any(m.get_type() == "COMMAND_LONG"
                                     for m in Peer().parse(bytes(received))))
            transport = b.links[0].transport
            assert isinstance(transport, TcpTransport) and transport.connections == 1
            connections[0].close()  # the vehicle side drops the connection
            await until(lambda: transport.connections == 2, timeout_s=5.0)
            assert b.stats().total.parse_errors == 0
    finally:
        server.close()
        for w in connections:
            w.close()
        await server.wait_closed()


async def test_tcp_connect_refused_keeps_retrying() -> None:
    async with Bridge(BridgeConfig(links=("tcp://127.0.0.1:1",))) as b:
        await asyncio.sleep(0.3)
        assert not b.links[0].transport.connected
        assert b.stats().total.packets_out == 0


async def test_serial_over_a_pty_pair() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    peer = Peer(9)
    os.set_blocking(master, False)
    try:
        async with Bridge(BridgeConfig(links=(f"serial://{path}?baud=115200",),
                                       admission=FIRST_HEARTBEAT)) as b:
            data = peer.heartbeat() + peer.position(5)
            os.write(master, data[:7])
            await asyncio.sleep(0.05)
            os.write(master, data[7:])
            await until(lambda: 9 in b.vehicles and b.vehicles[9].position is not None)
            out = bytearray()

            def sent(kind: str) -> list:
                with contextlib.suppress(BlockingIOError):
                    out.extend(os.read(master, 65536))
                return [m for m in Peer().parse(bytes(out)) if m.get_type() == kind]

            await until(lambda: sent("COMMAND_LONG"))  # telemetry requests came out
            b.send_acceleration(9, (0.0, 2.0, 0.0))
            await until(lambda: [m for m in sent("SET_POSITION_TARGET_LOCAL_NED")
                                  if m.afy == 2.0 and m.type_mask == 3135])
    finally:
        os.close(master)
        os.close(slave)


async def test_serial_missing_device_names_it() -> None:
    b = Bridge(BridgeConfig(links=("serial:///dev/does-not-exist?baud=57600",)))
    with pytest.raises(LinkError, match="cannot open serial port /dev/does-not-exist"):
        await b.start()


def _recording(path: Path, seconds: float = 2.0, hz: float = 20.0) -> float:
    veh, gcs = Peer(3), Peer(255)
    t0 = 1_700_000_000.0
    with TlogWriter(path) as w:
        n = int(seconds * hz)
        for i in range(n + 1):
            t = t0 + i / hz
            if i % 4 == 0:
                w.write(veh.heartbeat(), t)
                w.write(gcs.pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), t)
            w.write(veh.position(i, lat=47.0 + i * 1e-6), t)
    return seconds


async def test_replay_plays_vehicle_frames_with_timing_and_controls(tmp_path: Path) -> None:
    path = tmp_path / "rec.tlog"
    duration = _recording(path)
    async with Bridge(BridgeConfig(links=(f"replay://{path}?speed=4",),
                                   heartbeat_timeout_s=30)) as b:
        player = b.replay
        assert player is not None and player.duration_s == pytest.approx(duration)
        t0 = time.monotonic()
        await asyncio.wait_for(player.finished.wait(), 5.0)
        elapsed = time.monotonic() - t0
        assert duration / 4 * 0.8 < elapsed < duration / 4 + 0.4
        assert list(b.vehicles) == [3]  # the recording GCS (255) is not replayed as a vehicle
        assert b.links[0].counters().by_msgid[33] == 41
        assert b.stats().total.packets_out == 0  # read-only: nothing sent
        assert b.vehicles[3].lat == pytest.approx(47.0 + 40e-6)
        # Seek back to the middle, paused: nothing plays; resume at 2x: the rest plays.
        player.pause()
        player.seek(1.0)
        n = b.links[0].counters().by_msgid[33]
        await asyncio.sleep(0.3)
        assert b.links[0].counters().by_msgid[33] == n and player.position_s == 1.0
        player.set_speed(2.0)
        player.resume()
        await asyncio.sleep(0.1)
        assert 1.0 < player.position_s < 1.5
        await asyncio.wait_for(player.finished.wait(), 3.0)
        assert b.links[0].counters().by_msgid[33] == n + 21
        with pytest.raises(ValueError, match="speed"):
            player.set_speed(0)


async def test_replay_missing_file() -> None:
    b = Bridge(BridgeConfig(links=("replay:///nonexistent/x.tlog",)))
    with pytest.raises(LinkError, match="no such file"):
        await b.start()
