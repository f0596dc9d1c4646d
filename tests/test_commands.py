"""Commands against a pymavlink fake vehicle over real UDP: retries with incremented
confirmation, IN_PROGRESS then ACCEPTED, timeouts and refusals as outcomes."""

import asyncio
import os
from collections.abc import AsyncIterator

os.environ.setdefault("MAVLINK20", "1")

import pytest
from fake_vehicle import CommandScript, FakeVehicle

from mavlink_bridge import Bridge, BridgeConfig

ARM = 400


@pytest.fixture
async def pair() -> AsyncIterator[tuple[Bridge, FakeVehicle]]:
    bridge = Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), command_timeout_s=0.2,
                                 command_retries=3))
    await bridge.start()
    port = bridge.links[0].transport.local_address[1]
    fake = await FakeVehicle(2, ("127.0.0.1", port)).open()
    # Refuse nothing by default but answer telemetry requests fast.
    for _ in range(100):
        if 2 in bridge.vehicles:
            break
        await asyncio.sleep(0.02)
    assert 2 in bridge.vehicles
    try:
        yield bridge, fake
    finally:
        await fake.close()
        await bridge.stop()


async def test_retries_increment_confirmation(pair: tuple[Bridge, FakeVehicle]) -> None:
    bridge, fake = pair
    fake.scripts[ARM] = CommandScript(drop=2)
    out = await bridge.arm(2)
    assert out.ok and out.attempts == 3 and out.result == 0
    assert [m.confirmation for m in fake.scripts[ARM].seen] == [0, 1, 2]
    assert all(m.param1 == 1.0 for m in fake.scripts[ARM].seen)
    assert out.rtt_ms is not None and bridge.vehicles[2].command_rtt_ms == out.rtt_ms


async def test_in_progress_extends_the_wait(pair: tuple[Bridge, FakeVehicle]) -> None:
    bridge, fake = pair
    # Three IN_PROGRESS acks 0.15 s apart: 0.45 s in total, longer than one 0.2 s timeout.
    fake.scripts[22] = CommandScript(in_progress=3, progress_gap_s=0.15)
    fake.global_position(47.0, 8.0, 500.0, rel=0.0)
    await asyncio.sleep(0.1)
    out = await bridge.takeoff(2, 10.0)
    assert out.ok, out.detail
    assert out.attempts == 1  # waiting on progress is not a resend
    assert len(fake.scripts[22].seen) == 1
    assert fake.scripts[22].seen[0].param7 == pytest.approx(510.0)  # PX4: AMSL


async def test_timeout_gives_failed_outcome(pair: tuple[Bridge, FakeVehicle]) -> None:
    bridge, fake = pair
    fake.scripts[ARM] = CommandScript(drop=100)
    events = bridge.subscribe()
    out = await bridge.arm(2)
    assert not out.ok and out.result is None and out.attempts == 4
    assert "no COMMAND_ACK after 4 attempt" in out.detail
    assert len(fake.scripts[ARM].seen) == 4
    kinds = []
    while not events.empty():
        kinds.append(events.get_nowait().kind)
    assert "command_failed" in kinds


async def test_denied_is_not_retried(pair: tuple[Bridge, FakeVehicle]) -> None:
    bridge, fake = pair
    fake.scripts[ARM] = CommandScript(result=4)
    out = await bridge.arm(2)
    assert not out.ok and out.result == 4 and out.attempts == 1 and "FAILED" in out.detail


async def test_for_all_one_outcome_each_with_errors_as_values(
        pair: tuple[Bridge, FakeVehicle]) -> None:
    bridge, _ = pair
    outs = await bridge.for_all("arm", [2, 77])
    assert set(outs) == {2, 77}
    assert outs[2].ok
    assert not outs[77].ok and "no vehicle with system id 77" in outs[77].detail
    outs = await bridge.for_all("takeoff", [2], altitude_m=float("nan"))
    assert not outs[2].ok and "ValueError" in outs[2].detail
    with pytest.raises(ValueError, match="unknown fleet operation"):
        await bridge.for_all("explode", [2])


async def test_mode_commands_follow_the_autopilot(pair: tuple[Bridge, FakeVehicle]) -> None:
    bridge, fake = pair
    assert (await bridge.set_offboard(2)).ok
    assert (await bridge.hold(2)).ok
    assert (await bridge.land(2)).ok
    modes = fake.scripts[176].seen
    assert [(m.param1, m.param2, m.param3) for m in modes] == [(1, 6, 0), (1, 4, 3)]
    assert fake.scripts[21].seen  # PX4 land: MAV_CMD_NAV_LAND


async def test_telemetry_rates_requested_on_first_heartbeat(
        pair: tuple[Bridge, FakeVehicle]) -> None:
    _, fake = pair
    for _ in range(50):
        if len(fake.scripts.get(512, CommandScript()).seen) >= 1:
            break
        await asyncio.sleep(0.05)
    intervals = {int(m.param1): m.param2 for m in fake.scripts[511].seen}
    assert intervals[33] == 50000 and intervals[32] == 50000  # 20 Hz positions
    assert {245, 1, 30, 242} <= set(intervals)
    assert int(fake.scripts[512].seen[0].param1) == 242  # REQUEST_MESSAGE HOME_POSITION


async def test_low_telemetry_rate_is_requested_again(monkeypatch) -> None:
    import mavlink_bridge.bridge as bridge_module

    monkeypatch.setattr(bridge_module, "RATE_CHECK_S", 0.5)
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), command_timeout_s=0.1,
                                   command_retries=0, telemetry_rate_hz=20.0)) as bridge:
        port = bridge.links[0].transport.local_address[1]
        fake = await FakeVehicle(3, ("127.0.0.1", port)).open()
        try:
            for _ in range(100):   # admitted after 3 heartbeats over 1 s
                if 3 in bridge.vehicles:
                    break
                await asyncio.sleep(0.05)
            # Positions at 2 Hz, far below the 20 Hz asked for.
            for i in range(12):
                fake.global_position(47.0, 8.0, 500.0, t_ms=i * 500)
                await asyncio.sleep(0.1)
            requests = [m for m in fake.scripts[511].seen if int(m.param1) == 33]
            assert len(requests) >= 2
            assert all(m.param2 == 50000 for m in requests)
        finally:
            await fake.close()
