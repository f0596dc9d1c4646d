"""mavlink_bridge.clock: the injected clock (real, manual) the bridge reads and sleeps on; the
vehicle-to-GCS clock offset from telemetry stamps (minimum-delay
envelope) and TIMESYNC round trips, robust to jitter and reboots; and the bridge using it
against a stub vehicle on a delayed link."""

import asyncio
import random
import time

import pytest

from mavlink_bridge import Bridge, BridgeConfig
from mavlink_bridge.clock import ENVELOPE_WINDOW_S, MONOTONIC, ClockSync, ManualClock

OFFSET = 1234.5          # GCS clock = vehicle boot clock + this
RATE_HZ = 20.0


def _stream(sync: ClockSync, rng: random.Random, boot0: float, seconds: float, *,
            floor: float, jitter: float, offset: float = OFFSET) -> float:
    """Telemetry stamped at RATE_HZ from boot time ``boot0``, each delayed by ``floor`` plus
    exponential jitter of mean ``jitter``; returns the next boot time."""
    boot = boot0
    for _ in range(int(seconds * RATE_HZ)):
        sync.on_sample(boot, boot + offset + floor + rng.expovariate(1.0 / jitter))
        boot += 1.0 / RATE_HZ
    return boot


async def test_manual_clock_wakes_each_sleeper_when_its_time_comes() -> None:
    clock = ManualClock(10.0)
    woke: list[tuple[str, float]] = []

    async def sleeper(name: str, seconds: float) -> None:
        await clock.sleep(seconds)
        woke.append((name, clock.now()))

    tasks = [asyncio.create_task(sleeper(n, s)) for n, s in (("b", 2.0), ("a", 1.0), ("c", 2.0))]
    cancelled = asyncio.create_task(sleeper("x", 1.5))
    await asyncio.sleep(0)
    assert clock.sleepers == 4
    clock.advance(0.5)
    await asyncio.sleep(0)
    assert woke == []
    cancelled.cancel()
    clock.advance(2.5)   # one step past all of them: they wake in order of their deadlines
    await asyncio.gather(*tasks)
    assert woke == [("a", 13.0), ("b", 13.0), ("c", 13.0)] and clock.sleepers == 0
    assert cancelled.cancelled()
    await clock.sleep(0)   # no time to wait: returns at once, as asyncio.sleep(0)
    with pytest.raises(ValueError, match="only moves forward"):
        clock.advance(-1.0)


async def test_monotonic_clock_is_the_real_one() -> None:
    t0, m0 = MONOTONIC.now(), time.monotonic()
    await MONOTONIC.sleep(0.01)
    assert MONOTONIC.now() - t0 >= 0.01 and abs(t0 - m0) < 0.01


async def test_bridge_loops_sleep_on_the_injected_clock() -> None:
    """GCS heartbeats go out once per second of the bridge's clock, not of the wall clock."""
    loop = asyncio.get_running_loop()
    received: list[bytes] = []

    class Sink(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: object) -> None:
            received.append(data)

    sink, _ = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
    port = sink.get_extra_info("sockname")[1]
    clock = ManualClock()
    try:
        async with Bridge(BridgeConfig(links=(f"udpout://127.0.0.1:{port}",), timesync_hz=0),
                          clock=clock):
            deadline = time.monotonic() + 3.0
            while not received:   # the first heartbeat goes out as the loop starts
                assert time.monotonic() < deadline
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.1)
            assert len(received) == 1         # 0.1 s of wall time is no time on this clock
            for n in (2, 3, 4):
                clock.advance(1.0)
                while len(received) < n:
                    assert time.monotonic() < deadline + n
                    await asyncio.sleep(0.01)
            assert len(received) == 4
    finally:
        sink.close()


def test_envelope_ignores_jitter_and_keeps_the_delay_floor() -> None:
    sync = ClockSync()
    rng = random.Random(1)
    _stream(sync, rng, 100.0, 4.0, floor=0.05, jitter=0.1)
    assert sync.source == "envelope"
    # One-way stamps cannot see the floor: offset + smallest delay, within a few ms, although
    # the mean delay is 0.15 s and some packets are 0.5 s late.
    assert sync.offset_s == pytest.approx(OFFSET + 0.05, abs=0.01)
    assert sync.to_gcs(10.0) == pytest.approx(10.0 + OFFSET + 0.05, abs=0.01)
    assert sync.rtt_s is None and sync.estimate().uplink_latency_s is None


def test_timesync_round_trips_remove_the_floor() -> None:
    sync = ClockSync()
    rng = random.Random(2)
    boot = _stream(sync, rng, 100.0, 2.0, floor=0.2, jitter=0.03)
    for k in range(6):      # symmetric 0.2 s each way plus queueing jitter
        sent = boot + OFFSET + k * 0.3
        up, down = 0.2 + rng.expovariate(1 / 0.02), 0.2 + rng.expovariate(1 / 0.02)
        sync.on_timesync(sent, sent + up - OFFSET, sent + up + down)
    est = sync.estimate()
    assert est.source == "timesync"
    assert est.offset_s == pytest.approx(OFFSET, abs=0.03)
    assert est.uplink_latency_s == pytest.approx(0.22, abs=0.03)
    # A round trip of a request we never sent, or one that took absurdly long, is not used.
    sync.on_timesync(boot + OFFSET, boot - 100.0, boot + OFFSET + 60.0)
    assert sync.estimate().rtt_s == est.rtt_s


def test_offset_is_never_above_what_the_stamps_allow() -> None:
    # An asymmetric round trip (fast up, slow down) puts the NTP estimate 0.25 s above the
    # true offset, where telemetry would seem to arrive before it was sent: the envelope wins.
    sync = ClockSync()
    boot = _stream(sync, random.Random(3), 0.0, 1.0, floor=0.01, jitter=0.005)
    sync.on_timesync(boot + OFFSET, boot + 0.01, boot + OFFSET + 0.52)
    assert sync.offset_s == pytest.approx(OFFSET + 0.01, abs=0.002)


def test_reboot_restarts_the_estimate() -> None:
    sync = ClockSync()
    rng = random.Random(4)
    boot = _stream(sync, rng, 500.0, 3.0, floor=0.05, jitter=0.02)
    sync.on_timesync(boot + OFFSET, boot + 0.05, boot + OFFSET + 0.1)
    assert sync.source == "timesync"
    # The autopilot reboots: its boot clock starts at 0 again, 2 s later in GCS time.
    now = boot + OFFSET + 2.0
    assert sync.on_sample(0.0, now + 0.05)
    assert sync.resets == 1 and sync.source == "envelope"
    assert sync.offset_s == pytest.approx(now + 0.05, abs=1e-9)
    _stream(sync, rng, 0.05, 1.0, floor=0.05, jitter=0.02, offset=now)
    assert sync.offset_s == pytest.approx(now + 0.05, abs=0.01)


def test_reboot_while_silent_with_a_later_boot_time_restarts_too() -> None:
    sync = ClockSync()
    rng = random.Random(5)
    boot = _stream(sync, rng, 3.0, 1.0, floor=0.05, jitter=0.02)
    # Silent for 60 s, rebooted 50 s in: its boot clock reads 10 s, later than the 4 s before.
    assert boot < 10.0
    assert sync.on_sample(10.0, boot + OFFSET + 60.0)
    assert sync.offset_s == pytest.approx(boot + OFFSET + 50.0, abs=1e-9)


def test_reordered_packets_are_not_a_reboot() -> None:
    sync = ClockSync()
    rng = random.Random(6)
    boot = _stream(sync, rng, 50.0, 1.0, floor=0.05, jitter=0.02)
    assert not sync.on_sample(boot - 0.3, boot + OFFSET + 0.1)   # an old packet, late
    assert sync.resets == 0
    assert sync.offset_s == pytest.approx(OFFSET + 0.05, abs=0.01)


def test_window_follows_a_route_change() -> None:
    sync = ClockSync()
    rng = random.Random(7)
    boot = _stream(sync, rng, 0.0, 2.0, floor=0.01, jitter=0.005)
    # The floor rises to 0.3 s (another radio hop): after one window the estimate follows.
    _stream(sync, rng, boot, ENVELOPE_WINDOW_S + 1.0, floor=0.3, jitter=0.005)
    assert sync.offset_s == pytest.approx(OFFSET + 0.3, abs=0.01)
    assert sync.resets == 0


@pytest.mark.timeout(60)
async def test_bridge_measures_a_stub_links_latency() -> None:
    sim = pytest.importorskip("sim_sitl_stub")
    scale, latency = 2.0, 0.2
    port = sim.free_udp_base_port(1)
    cfg = sim.StubConfig(time_scale=scale, latency_s=latency)
    async with sim.StubFleet(1, cfg, gcs_port=port) as fleet, Bridge(BridgeConfig(
            links=(f"udpin://127.0.0.1:{port}",), origin=fleet.config.home,
            time_scale=scale, timesync_hz=4.0)) as bridge:
        assert await bridge.wait_for_vehicles(1, timeout_s=20) == [1]
        deadline = time.monotonic() + 30
        while True:
            st = bridge.vehicles[1]
            if st.clock_source == "timesync" and st.latency_s is not None:
                break
            assert time.monotonic() < deadline, st
            await asyncio.sleep(0.05)
        await asyncio.sleep(2.0)     # a few more round trips
        st = bridge.vehicles[1]
    # The stub answers TIMESYNC like PX4 (its boot time in tc1): both directions are seen, in
    # the vehicles' (simulated) seconds. Scheduling on a loaded machine only adds delay.
    assert latency * 0.6 <= st.uplink_latency_s <= latency + 0.3, st
    assert latency * 0.6 <= st.latency_s <= latency + 0.3, st
    assert 0.0 <= st.fix_age_s - st.latency_s <= 1.0, st
