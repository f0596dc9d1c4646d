"""ArduPilot Copter personality over real UDP with a plain pymavlink GCS."""

import math

import pytest

from sim_sitl_stub import StubFleet
from sim_sitl_stub.testing import GcsLink, one_vehicle

pytestmark = pytest.mark.timeout(60)

ARM, SET_MODE, TAKEOFF, LAND = 400, 176, 22, 21
STABILIZE, GUIDED, LOITER, LAND_MODE = 0, 4, 5, 9
ACCEPTED, FAILED = 0, 4
GLOBAL_POSITION_INT = 33


def copter(ready_after_s: float = 0.0, time_scale: float = 4.0, ideal: bool = False):
    return one_vehicle("ardupilot", ready_after_s=ready_after_s, time_scale=time_scale, ideal=ideal)


async def guided_airborne(fleet: StubFleet, gcs: GcsLink, altitude: float = 5.0) -> None:
    assert (await gcs.command(1, SET_MODE, 1, GUIDED)).result == ACCEPTED
    assert (await gcs.command(1, ARM, 1)).result == ACCEPTED
    ack = await gcs.command(1, TAKEOFF, 0, 0, 0, 0, 0, 0, altitude)  # param7 relative altitude
    assert ack.result == ACCEPTED
    while fleet.vehicles[0].state.position[2] > -altitude + 0.1:
        await fleet.sleep(0.1)
    await fleet.sleep(2.0)


async def test_heartbeat_identifies_ardupilot_copter() -> None:
    async with copter() as (_, gcs):
        hb = await gcs.recv("HEARTBEAT")
        assert (hb.autopilot, hb.type, hb.custom_mode, hb.get_srcComponent()) == (3, 2, 0, 1)


async def test_silent_but_heartbeat_until_streams_are_requested() -> None:
    async with copter(ready_after_s=0.5) as (fleet, gcs):
        await gcs.command(1, ARM, 1)  # refused (not ready): produces a STATUSTEXT too
        msgs = await gcs.collect(0.5)  # 2 s simulated
        assert {m.get_type() for m in msgs} <= {"HEARTBEAT", "STATUSTEXT", "COMMAND_ACK"}
        assert any(m.get_type() == "HEARTBEAT" for m in msgs)

        gcs.set_message_interval(1, GLOBAL_POSITION_INT, 100_000)  # 10 Hz
        ack = await gcs.recv("COMMAND_ACK", lambda m: m.command == 511)
        assert ack.result == ACCEPTED
        await gcs.recv("GLOBAL_POSITION_INT")
        start = fleet.time
        msgs = await gcs.collect(0.5)
        n = sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs)
        assert n == pytest.approx(10.0 * (fleet.time - start), abs=2.5)

        gcs.set_message_interval(1, GLOBAL_POSITION_INT, -1)  # stop
        await gcs.recv("COMMAND_ACK", lambda m: m.command == 511)
        await fleet.sleep(0.3)
        msgs = await gcs.collect(0.3)
        assert not any(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs)

        gcs.set_message_interval(1, GLOBAL_POSITION_INT, 0)  # default rate
        await gcs.recv("GLOBAL_POSITION_INT", timeout_s=2.0)


async def test_arming_refused_until_ready_with_prearm_text() -> None:
    async with copter(ready_after_s=4.0) as (fleet, gcs):
        mark = gcs.mark()
        assert (await gcs.command(1, ARM, 1)).result == FAILED
        assert (await gcs.recv("STATUSTEXT", since=mark)).text.startswith("PreArm")
        await fleet.sleep(4.2 - fleet.time)
        assert (await gcs.command(1, ARM, 1)).result == ACCEPTED


async def test_setpoints_ignored_until_guided_and_airborne() -> None:
    async with copter() as (fleet, gcs):
        assert (await gcs.command(1, ARM, 1)).result == ACCEPTED  # STABILIZE, on the ground
        for _ in range(10):
            gcs.send_accel(1, (0.0, 0.0, -3.0))
            await fleet.sleep(0.1)
        assert fleet.vehicles[0].state.position[2] == 0.0
        assert (await gcs.command(1, SET_MODE, 1, GUIDED)).result == ACCEPTED
        for _ in range(10):  # GUIDED but on the ground: still ignored
            gcs.send_accel(1, (0.0, 0.0, -3.0))
            await fleet.sleep(0.1)
        assert fleet.vehicles[0].state.position[2] == 0.0
        # Takeoff in GUIDED, then setpoints are followed.
        ack = await gcs.command(1, TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)
        assert ack.result == ACCEPTED
        while fleet.vehicles[0].state.position[2] > -3.9:
            await fleet.sleep(0.1)
        await fleet.sleep(2.0)
        s0 = fleet.vehicles[0].state
        assert s0.position[2] == pytest.approx(-4.0, abs=0.15)
        for _ in range(10):
            gcs.send_accel(1, (1.0, 0.0, 0.0))
            await fleet.sleep(0.1)
        assert fleet.vehicles[0].state.velocity[0] > 0.6


async def test_takeoff_only_in_guided_and_armed() -> None:
    async with copter() as (fleet, gcs):
        assert (await gcs.command(1, TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)).result == FAILED
        await gcs.command(1, ARM, 1)
        assert (await gcs.command(1, TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)).result == FAILED  # STABILIZE
        await gcs.command(1, SET_MODE, 1, GUIDED)
        assert (await gcs.command(1, TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)).result == ACCEPTED
        await fleet.sleep(1.0)
        assert -fleet.vehicles[0].state.velocity[2] == pytest.approx(2.5, abs=0.3)  # WPNAV_SPEED_UP


async def test_acceleration_target_times_out_after_guid_timeout_then_hovers() -> None:
    async with copter() as (fleet, gcs):
        await guided_airborne(fleet, gcs)
        for _ in range(5):
            gcs.send_accel(1, (1.0, 0.0, 0.0))
            await fleet.sleep(0.1)
        last = fleet.time
        v_start = fleet.vehicles[0].state.velocity[0]
        await fleet.sleep(2.0)  # the last target still applies until GUID_TIMEOUT = 3 s
        s = fleet.vehicles[0].state
        assert s.mode == "GUIDED"
        assert s.velocity[0] > v_start + 1.5
        await fleet.sleep(3.0 - (fleet.time - last) + 3.0)  # timed out, then braked
        s = fleet.vehicles[0].state
        speed = math.sqrt(sum(c * c for c in s.velocity))
        assert speed < 0.15 and s.mode == "GUIDED"
        p = s.position
        await fleet.sleep(2.0)
        q = fleet.vehicles[0].state.position
        assert math.dist(p, q) < 0.1  # hovering in place
        assert q[2] == pytest.approx(-5.0, abs=0.2)


async def test_land_mode_lands_and_disarms() -> None:
    async with copter(time_scale=6.0) as (fleet, gcs):
        await guided_airborne(fleet, gcs, altitude=3.0)
        assert (await gcs.command(1, SET_MODE, 1, LAND_MODE)).result == ACCEPTED
        await fleet.sleep(2.0)
        assert fleet.vehicles[0].state.velocity[2] == pytest.approx(0.5, abs=0.05)  # LAND_SPEED
        await gcs.recv("HEARTBEAT", lambda m: not m.base_mode & 128, timeout_s=5.0)
        s = fleet.vehicles[0].state
        assert s.landed and not s.armed and s.mode == "LAND" and s.custom_mode == LAND_MODE


async def test_nav_land_command_switches_to_land() -> None:
    async with copter(time_scale=6.0) as (fleet, gcs):
        await guided_airborne(fleet, gcs, altitude=2.0)
        assert (await gcs.command(1, LAND)).result == ACCEPTED
        hb = await gcs.recv("HEARTBEAT", lambda m: m.custom_mode == LAND_MODE)
        assert hb.base_mode & 128


async def test_loiter_and_unknown_modes() -> None:
    async with copter() as (fleet, gcs):
        assert (await gcs.command(1, SET_MODE, 1, LOITER)).result == ACCEPTED
        assert fleet.vehicles[0].state.mode == "LOITER"
        assert (await gcs.command(1, SET_MODE, 1, 42)).result == FAILED
        assert (await gcs.command(1, SET_MODE, 1, LAND_MODE)).result == ACCEPTED
        assert (await gcs.command(1, ARM, 1)).result == FAILED  # LAND is not armable


async def test_request_data_stream_starts_and_stops_a_group() -> None:
    async with copter() as (fleet, gcs):
        gcs.conn.mav.request_data_stream_send(1, 1, 6, 5, 1)  # POSITION group at 5 Hz
        await gcs.recv("GLOBAL_POSITION_INT")
        await gcs.recv("LOCAL_POSITION_NED")
        gcs.conn.mav.request_data_stream_send(1, 1, 6, 5, 0)  # stop
        await fleet.sleep(0.5)
        msgs = await gcs.collect(0.3)
        assert not any(m.get_type() in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED") for m in msgs)


async def test_rtl_climbs_returns_home_lands_and_disarms() -> None:
    async with copter(time_scale=10.0) as (fleet, gcs):
        mark = gcs.mark()
        gcs.conn.mav.param_set_send(1, 1, b"RTL_ALT", 500.0, 9)  # 5 m, in cm
        await gcs.recv("PARAM_VALUE", since=mark)
        await guided_airborne(fleet, gcs, altitude=3.0)
        for _ in range(60):  # position target 6 m north (type_mask: position only)
            gcs.send_setpoint(1, 3576, pos=(6.0, 0.0, -3.0))
            await fleet.sleep(0.1)
        assert fleet.vehicles[0].state.position[0] == pytest.approx(6.0, abs=0.2)
        assert (await gcs.command(1, 20)).result == ACCEPTED  # MAV_CMD_NAV_RETURN_TO_LAUNCH
        assert fleet.vehicles[0].state.mode == "RTL"
        top = await fleet.wait_until(lambda: fleet.vehicles[0].state.position[2] < -4.9, 5.0)
        assert fleet.vehicles[0].state.position[0] > 5.0  # climbed before turning home
        assert top > 0
        await fleet.wait_until(lambda: not fleet.vehicles[0].state.armed, 40.0)
        s = fleet.vehicles[0].state
        assert s.landed and s.mode == "RTL"
        assert math.hypot(s.position[0], s.position[1]) < 0.3


async def test_late_ekf_origin_home_first_then_local_position_then_arming() -> None:
    """ArduCopter SITL: HOME_POSITION from ~15 s, LOCAL_POSITION_NED and arming only once the
    EKF has an origin (~37 s); here 1 s and 3 s of simulated time."""
    from sim_sitl_stub import StubConfig, free_udp_base_port

    port = free_udp_base_port(1)
    gcs = GcsLink(port)
    config = StubConfig(autopilot="ardupilot", ready_after_s=0.0, home_after_s=1.0,
                        origin_after_s=3.0, time_scale=4.0)
    try:
        async with StubFleet(1, config, base_port=port) as fleet:
            await gcs.recv("HEARTBEAT")
            for msgid in (GLOBAL_POSITION_INT, 32, 242):
                gcs.set_message_interval(1, msgid, 100_000)
            await gcs.recv("GLOBAL_POSITION_INT")
            assert fleet.time < 1.0
            mark = gcs.mark()
            assert (await gcs.command(1, ARM, 1)).result == FAILED
            text = await gcs.recv("STATUSTEXT", since=mark)
            assert "EKF" in text.text
            home = await gcs.recv("HOME_POSITION", timeout_s=5.0)
            assert home.latitude != 0 and fleet.time >= 1.0
            local = await gcs.recv("LOCAL_POSITION_NED", timeout_s=5.0)
            assert local.time_boot_ms >= 3000
            assert (await gcs.command(1, ARM, 1)).result == ACCEPTED
    finally:
        gcs.close()


async def test_link_cut_silences_both_ways_and_comes_back() -> None:
    async with copter() as (fleet, gcs):
        fleet.set_link(0, up=False)
        await fleet.sleep(0.3)
        gcs.poll()
        assert not await gcs.collect(0.5)      # 2 s simulated: not even a heartbeat
        fleet.set_link(0, up=True)
        await gcs.recv("HEARTBEAT", timeout_s=3.0)
