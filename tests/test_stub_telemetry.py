"""sim_sitl_stub.telemetry: stream scheduling, SET/GET_MESSAGE_INTERVAL, message contents."""

import contextlib
import math
from collections.abc import AsyncIterator

import pytest

from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port
from sim_sitl_stub.telemetry import Battery, StreamScheduler
from sim_sitl_stub.testing import GcsLink

pytestmark = pytest.mark.timeout(60)


def test_scheduler_rate_phase_and_stop() -> None:
    s = StreamScheduler()
    s.set_rate(33, 10.0, now=0.0)
    fired = [t / 100 for t in range(0, 101) if 33 in s.due(t / 100)]
    assert len(fired) == 11  # t = 0, 0.1, ..., 1.0
    assert fired[1] == pytest.approx(0.1)
    assert s.interval_us(33) == 100_000
    s.set_rate(33, 0.0, now=1.0)
    assert s.interval_us(33) == -1
    assert s.due(5.0) == []


def test_scheduler_skips_missed_periods_instead_of_bursting() -> None:
    s = StreamScheduler()
    s.set_rate(30, 50.0, now=0.0)
    s.due(0.0)
    assert s.due(10.0) == [30]  # a 10 s stall: one message, not 500
    assert s.due(10.001) == []


def test_scheduler_keeps_the_rate_when_ticks_jitter() -> None:
    # Scheduler ticks 10-30 ms apart (a busy machine) against a 50 Hz stream: a late tick is
    # made up by the next one, so the stream keeps its rate (skipping there would give ~43 Hz).
    s = StreamScheduler()
    s.set_rate(33, 50.0, now=0.0)
    gaps = [0.010, 0.012, 0.015, 0.030, 0.011]
    t, sent, k = 0.0, 0, 0
    while t < 10.0:
        sent += 33 in s.due(t)
        t += gaps[k % len(gaps)]
        k += 1
    assert 49.0 * 10 <= sent <= 50 * 10 + 1


def test_battery_drains_only_while_armed() -> None:
    b = Battery()
    b.drain(600.0, armed=False)
    assert b.remaining == 1.0
    full = b.cell_voltage
    b.drain(600.0, armed=True)  # 10 min at the hover current
    assert 0.0 < b.remaining < 1.0
    assert b.cell_voltage < full


@contextlib.asynccontextmanager
async def link(autopilot: str, time_scale: float = 4.0) -> AsyncIterator[tuple[StubFleet, GcsLink]]:
    port = free_udp_base_port(1)
    gcs = GcsLink(port)
    config = StubConfig(autopilot=autopilot, ready_after_s=0.0, time_scale=time_scale)  # type: ignore[arg-type]
    try:
        async with StubFleet(1, config, base_port=port) as fleet:
            await gcs.recv("HEARTBEAT")
            yield fleet, gcs
    finally:
        gcs.close()


async def rate(fleet: StubFleet, gcs: GcsLink, name: str, wall_s: float = 0.5) -> float:
    start = fleet.time
    msgs = await gcs.collect(wall_s)
    return sum(m.get_type() == name for m in msgs) / (fleet.time - start)


async def test_px4_interval_zero_restores_the_default_and_minus_one_stops() -> None:
    async with link("px4") as (fleet, gcs):
        assert await rate(fleet, gcs, "LOCAL_POSITION_NED") == pytest.approx(20.0, rel=0.2)
        ack = await gcs.command(1, 511, 32, 200_000)  # 5 Hz
        assert ack.result == 0
        assert await rate(fleet, gcs, "LOCAL_POSITION_NED") == pytest.approx(5.0, rel=0.3)
        await gcs.command(1, 511, 32, 0)
        assert await rate(fleet, gcs, "LOCAL_POSITION_NED") == pytest.approx(20.0, rel=0.2)
        await gcs.command(1, 511, 32, -1)
        await fleet.sleep(0.2)
        assert await rate(fleet, gcs, "LOCAL_POSITION_NED") == 0.0
        assert (await gcs.command(1, 511, 9999, 100_000)).result == 2  # unknown message: DENIED


async def test_get_message_interval_reports_the_current_interval() -> None:
    async with link("ardupilot") as (_, gcs):
        mark = gcs.mark()
        assert (await gcs.command(1, 510, 33)).result == 0
        reply = await gcs.recv("MESSAGE_INTERVAL", since=mark)
        assert (reply.message_id, reply.interval_us) == (33, -1)  # ArduPilot: not streamed
        await gcs.command(1, 511, 33, 250_000)
        mark = gcs.mark()
        await gcs.command(1, 510, 33)
        assert (await gcs.recv("MESSAGE_INTERVAL", since=mark)).interval_us == 250_000


async def test_request_message_sends_one_message_and_status_fields() -> None:
    async with link("ardupilot") as (fleet, gcs):
        for msgid, name in (
            (1, "SYS_STATUS"),
            (24, "GPS_RAW_INT"),
            (147, "BATTERY_STATUS"),
            (193, "EKF_STATUS_REPORT"),
            (245, "EXTENDED_SYS_STATE"),
        ):
            mark = gcs.mark()
            assert (await gcs.command(1, 512, msgid)).result == 0
            msg = await gcs.recv(name, since=mark)
            if name == "SYS_STATUS":
                assert msg.voltage_battery == pytest.approx(16800, abs=5)
                assert msg.onboard_control_sensors_health & 0x10000000  # pre-arm checks pass
                # Geofence: none configured, not breached (MAVProxy: no "fence breach").
                assert msg.onboard_control_sensors_health & 0x100000
                assert not msg.onboard_control_sensors_present & 0x100000
            elif name == "GPS_RAW_INT":
                assert msg.fix_type == 3 and msg.satellites_visible >= 6
            elif name == "BATTERY_STATUS":
                assert msg.battery_remaining == 100 and msg.voltages[0] == 4200
            elif name == "EKF_STATUS_REPORT":
                assert msg.flags & 0x18 == 0x18  # horizontal position relative/absolute OK
            else:
                assert msg.landed_state == 1  # ON_GROUND
        await fleet.sleep(0.5)
        msgs = await gcs.collect(0.3)
        assert {m.get_type() for m in msgs} <= {"HEARTBEAT", "STATUSTEXT"}  # one-off, not a stream


async def test_attitude_tilts_with_the_acceleration() -> None:
    async with link("px4", time_scale=2.0) as (fleet, gcs):
        v = fleet.vehicles[0]
        await gcs.command(1, 400, 1)
        await gcs.command(1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        await fleet.wait_until(lambda: v.state.mode == "AUTO.LOITER", 10.0)
        for _ in range(12):
            gcs.send_accel(1, (2.0, -1.0, 0.0))
            await fleet.sleep(0.1)
        assert (await gcs.command(1, 176, 1, 6)).result == 0
        for _ in range(10):
            gcs.send_accel(1, (2.0, -1.0, 0.0))
            await fleet.sleep(0.1)
        att = await gcs.recv("ATTITUDE")
        assert att.pitch == pytest.approx(-math.atan2(2.0, 9.80665), abs=0.01)  # nose down
        assert att.roll == pytest.approx(math.atan2(-1.0, 9.80665), abs=0.01)  # left
