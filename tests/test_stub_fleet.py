"""StubFleet: ports, homes, link loss, reply addressing, link impairments, time scale."""

import math
import socket
import time

import pytest

from sim_sitl_stub import StubConfig, StubConfigError, StubFleet, free_udp_base_port
from sim_sitl_stub.geo import geodetic_to_ned, ned_to_geodetic
from sim_sitl_stub.testing import GcsLink

pytestmark = pytest.mark.timeout(60)


def test_free_udp_base_port_gives_bindable_consecutive_ports() -> None:
    base = free_udp_base_port(4)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    try:
        for i, s in enumerate(socks):
            s.bind(("127.0.0.1", base + i))
    finally:
        for s in socks:
            s.close()
    with pytest.raises(StubConfigError):
        free_udp_base_port(0)


def test_free_udp_base_port_asks_the_port_source_when_one_is_set() -> None:
    from sim_sitl_stub import fleet

    installed = fleet._port_source          # the test suite's allocator (conftest.py)
    asked: list[tuple[int, str]] = []
    fleet.use_port_source(lambda count, host: asked.append((count, host)) or 23_456)
    try:
        assert free_udp_base_port(3) == 23_456 and asked == [(3, "127.0.0.1")]
        fleet.use_port_source(None)         # its own probe of the ephemeral range
        base = free_udp_base_port(2)
        assert asked == [(3, "127.0.0.1")] and 1024 <= base <= 65534
    finally:
        fleet.use_port_source(installed)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"time_scale": 0.0}, "time_scale"),
        ({"physics_hz": 50.0}, "physics_hz"),
        ({"packet_loss": 1.0}, "packet_loss"),
        ({"autopilot": "inav"}, "autopilot"),
        ({"home": (95.0, 0.0, 0.0)}, "home"),
        ({"tau_s": -0.1}, "tau_s"),
        ({"wind_ned": (1.0, math.nan, 0.0)}, "wind_ned"),
        ({"signing_key": b"short"}, "signing_key"),
    ],
)
def test_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(StubConfigError, match=field):
        StubConfig(**kwargs)


def test_fleet_argument_errors() -> None:
    with pytest.raises(StubConfigError, match="count"):
        StubFleet(0)
    with pytest.raises(StubConfigError, match="autopilots"):
        StubFleet(2, autopilots=["px4"])
    with pytest.raises(StubConfigError, match="autopilots"):
        StubFleet(1, autopilots=["apm"])
    with pytest.raises(StubConfigError, match="base_port"):
        StubFleet(4, base_port=65534)
    with pytest.raises(StubConfigError, match="gcs_port"):
        StubFleet(1, base_port=None)


def test_geo_round_trip() -> None:
    origin = (47.397742, 8.545594, 488.0)
    lat, lon, alt = ned_to_geodetic(origin, 120.0, -35.0, -7.5)
    assert geodetic_to_ned(origin, lat, lon, alt) == pytest.approx((120.0, -35.0, -7.5), abs=1e-9)


async def test_each_vehicle_sends_to_its_port_with_its_sysid_and_home() -> None:
    base = free_udp_base_port(3)
    links = [GcsLink(base + i) for i in range(3)]
    config = StubConfig(spacing_m=7.0, time_scale=2.0)
    try:
        async with StubFleet(3, config, base_port=base, autopilots=["px4", "ardupilot", "px4"]):
            for i, link in enumerate(links):
                hb = await link.recv("HEARTBEAT")
                assert hb.get_srcSystem() == i + 1
                assert hb.autopilot == (3 if i == 1 else 12)
            links[1].set_message_interval(2, 33, 100_000)  # ArduPilot: ask for positions
            for i, link in enumerate(links):
                g = await link.recv("GLOBAL_POSITION_INT")
                n, e, d = geodetic_to_ned(config.home, g.lat / 1e7, g.lon / 1e7, g.alt / 1e3)
                assert (n, e, d) == pytest.approx((0.0, 7.0 * i, 0.0), abs=0.02)
    finally:
        for link in links:
            link.close()


async def test_stop_vehicle_silences_only_that_vehicle() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    try:
        async with StubFleet(2, StubConfig(time_scale=4.0), base_port=None, gcs_port=port) as fleet:
            await link.collect(0.3)
            await fleet.stop_vehicle(0)
            assert fleet.vehicles[0].local_address is None
            msgs = await link.collect(0.6)
            senders = {m.get_srcSystem() for m in msgs}
            assert senders == {2}
            with pytest.raises(IndexError):
                await fleet.stop_vehicle(5)
    finally:
        link.close()


async def test_vehicle_answers_the_source_of_the_last_datagram() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    other.setblocking(False)
    try:
        async with StubFleet(1, StubConfig(time_scale=4.0), base_port=port) as fleet:
            await link.recv("HEARTBEAT")
            vehicle = fleet.vehicles[0]
            assert vehicle.gcs_address == ("127.0.0.1", port)
            # A second GCS talks to the vehicle's own socket: the vehicle now answers it.
            hb = link.conn.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(link.conn.mav)
            other.sendto(hb, vehicle.local_address)
            await fleet.wait_until(lambda: vehicle.gcs_address == other.getsockname(), 2.0)
            await fleet.sleep(1.2)
            data = other.recv(4096)
            assert data[0] == 0xFD  # a MAVLink 2 frame
    finally:
        other.close()
        link.close()


async def test_time_scale_runs_simulated_time_faster() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    try:
        async with StubFleet(1, StubConfig(time_scale=5.0), base_port=port) as fleet:
            t0, w0 = fleet.time, time.monotonic()
            msgs = await link.collect(1.0)
            ratio = (fleet.time - t0) / (time.monotonic() - w0)
            beats = sum(m.get_type() == "HEARTBEAT" for m in msgs)
        assert ratio == pytest.approx(5.0, rel=0.2)
        assert 4 <= beats <= 6  # HEARTBEAT at 1 Hz of simulated time
    finally:
        link.close()


async def test_packet_loss_drops_a_seeded_fraction_and_noise_perturbs_positions() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    config = StubConfig(packet_loss=0.5, position_noise_m=0.2, seed=11, time_scale=1.0)
    try:
        async with StubFleet(1, config, base_port=port) as fleet:
            msgs = await link.collect(1.0)
            n = sum(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
            sent = fleet.time * 20.0  # PX4 streams LOCAL_POSITION_NED at 20 Hz
            assert 0.25 * sent < n < 0.75 * sent
            xs = [m.x for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
            assert len(set(xs)) == len(xs)  # noisy, while the true position is exactly 0
            assert fleet.vehicles[0].state.position == (0.0, 0.0, 0.0)
            assert max(abs(x) for x in xs) < 1.0  # 5 sigma
    finally:
        link.close()


async def test_latency_delays_both_directions() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    try:
        async with StubFleet(1, StubConfig(latency_s=0.1), base_port=port):
            await link.recv("HEARTBEAT")
            start = time.monotonic()
            ack = await link.command(1, 400, 0)
            rtt = time.monotonic() - start
            assert ack.result == 0
            assert rtt >= 0.2  # 0.1 s each way
    finally:
        link.close()


async def test_sixty_four_vehicles_in_one_process() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    link.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    autopilots = ["px4" if i % 2 else "ardupilot" for i in range(64)]
    try:
        config = StubConfig(time_scale=2.0)
        async with StubFleet(64, config, base_port=None, gcs_port=port, autopilots=autopilots):
            seen: dict[int, int] = {}
            msgs = await link.collect(1.2)
            for m in msgs:
                if m.get_type() == "HEARTBEAT":
                    seen[m.get_srcSystem()] = m.autopilot
        assert sorted(seen) == list(range(1, 65))
        assert all(seen[i + 1] == (12 if ap == "px4" else 3) for i, ap in enumerate(autopilots))
    finally:
        link.close()


async def test_a_share_of_a_larger_fleet_keeps_its_system_ids_and_homes() -> None:
    """Vehicles 33..34 of a fleet split over stub processes (serve --stub 64 and more)."""
    base = free_udp_base_port(2)
    links = [GcsLink(base + i) for i in range(2)]
    config = StubConfig(spacing_m=2.0, time_scale=2.0)
    try:
        async with StubFleet(2, config, base_port=base, first_index=32):
            for i, link in enumerate(links):
                assert (await link.recv("HEARTBEAT")).get_srcSystem() == 33 + i
                g = await link.recv("GLOBAL_POSITION_INT")
                n, e, _ = geodetic_to_ned(config.home, g.lat / 1e7, g.lon / 1e7, g.alt / 1e3)
                assert (n, e) == pytest.approx((0.0, 2.0 * (32 + i)), abs=0.02)
    finally:
        for link in links:
            link.close()
    with pytest.raises(StubConfigError, match="first_index"):
        StubFleet(2, config, base_port=base, first_index=253)
