"""PX4 personality over real UDP, with a plain pymavlink GCS (sim_sitl_stub.testing.GcsLink)."""

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator

import pytest

from sim_sitl_stub import StubConfig, StubFleet
from sim_sitl_stub.geo import geodetic_to_ned
from sim_sitl_stub.px4 import custom_mode_of
from sim_sitl_stub.testing import GcsLink, one_vehicle

pytestmark = pytest.mark.timeout(60)

HOME = StubConfig().home
OFFBOARD = 6 << 16
LOITER = 4 << 16 | 3 << 24
ARM, SET_MODE, TAKEOFF, LAND = 400, 176, 22, 21
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3


def px4(ready_after_s: float = 0.0, time_scale: float = 2.0, ideal: bool = False):
    return one_vehicle("px4", ready_after_s=ready_after_s, time_scale=time_scale, ideal=ideal)


@contextlib.asynccontextmanager
async def accel_stream(
    fleet: StubFleet, gcs: GcsLink, accel: tuple[float, float, float], hz: float = 10.0
) -> AsyncIterator[list[float]]:
    """Stream acceleration setpoints at ``hz`` of simulated time while the block runs; yields
    the list of simulated send times."""
    sent: list[float] = []

    async def run() -> None:
        while True:
            gcs.send_accel(1, accel)
            sent.append(fleet.time)
            await fleet.sleep(1.0 / hz)

    task = asyncio.create_task(run())
    try:
        yield sent
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_heartbeat_identifies_px4_quadrotor_at_1hz() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        hb = await gcs.recv("HEARTBEAT")
        assert (hb.autopilot, hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (12, 2, 1, 1)
        assert hb.custom_mode == LOITER == custom_mode_of("AUTO.LOITER")
        assert hb.base_mode & 1 and not hb.base_mode & 128
        start = fleet.time
        msgs = await gcs.collect(1.0)  # 4 s simulated
        beats = [m for m in msgs if m.get_type() == "HEARTBEAT"]
        elapsed = fleet.time - start
        assert abs(len(beats) - elapsed) <= 1.0


async def test_arming_refused_until_ready_then_accepted() -> None:
    async with px4(ready_after_s=3.0, time_scale=2.0) as (fleet, gcs):
        mark = gcs.mark()
        ack = await gcs.command(1, ARM, 1)
        assert ack.result == TEMPORARILY_REJECTED
        text = await gcs.recv("STATUSTEXT", since=mark)
        assert "not ready" in text.text
        assert not fleet.vehicles[0].state.armed
        await fleet.sleep(3.2 - fleet.time)
        ack = await gcs.command(1, ARM, 1)
        assert ack.result == ACCEPTED and ack.target_system == 255
        hb = await gcs.recv("HEARTBEAT", lambda m: m.base_mode & 128)
        assert hb.system_status == 4  # MAV_STATE_ACTIVE
        assert (await gcs.command(1, ARM, 0)).result == ACCEPTED
        assert not fleet.vehicles[0].state.armed


async def test_unknown_command_is_unsupported() -> None:
    async with px4() as (_, gcs):
        ack = await gcs.command(1, 31000, 1)  # MAV_CMD_WAYPOINT_USER_1: not implemented
        assert ack.result == UNSUPPORTED and ack.command == 31000


async def test_offboard_needs_a_recent_setpoint_and_falls_back_to_hold() -> None:
    async with px4() as (fleet, gcs):
        assert (await gcs.command(1, ARM, 1)).result == ACCEPTED
        mark = gcs.mark()
        ack = await gcs.command(1, SET_MODE, 1, 6)
        assert ack.result == DENIED
        assert "Offboard" in (await gcs.recv("STATUSTEXT", since=mark)).text
        gcs.send_accel(1, (0.0, 0.0, 0.0))
        await fleet.sleep(1.3)  # older than COM_OF_LOSS_T = 1 s: stale, as on PX4
        assert (await gcs.command(1, SET_MODE, 1, 6)).result == DENIED

        async with accel_stream(fleet, gcs, (0.0, 0.0, -1.0)) as sent:
            await fleet.sleep(0.05)  # one fresh setpoint is enough (offboardCheck.cpp)
            assert (await gcs.command(1, SET_MODE, 1, 6)).result == ACCEPTED
            hb = await gcs.recv("HEARTBEAT", lambda m: m.custom_mode == OFFBOARD)
            assert hb.base_mode & 128
            await fleet.sleep(1.0)
            assert fleet.vehicles[0].state.velocity[2] < -0.5  # climbing as commanded
        last_setpoint = sent[-1]
        mark = gcs.mark()
        switched = await fleet.wait_until(lambda: fleet.vehicles[0].state.mode != "OFFBOARD", 3.0)
        # COM_OF_LOSS_T = 1 s after the last setpoint; slack for scheduler ticks under CPU load.
        assert 1.0 <= switched - last_setpoint <= 1.25
        assert fleet.vehicles[0].state.mode == "AUTO.LOITER"
        await gcs.recv("HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout_s=3.0, since=mark)
        text = await gcs.recv("STATUSTEXT", lambda m: "offboard" in m.text.lower(), since=mark - 50)
        assert "Hold" in text.text
        await fleet.sleep(3.0)
        v = fleet.vehicles[0].state.velocity
        assert math.sqrt(sum(c * c for c in v)) < 0.2  # holding


async def test_offboard_acceleration_moves_the_vehicle_by_the_lagged_double_integrator() -> None:
    # The --ideal vehicle (the honest one is held to the measured table in test_stub_response).
    async with px4(time_scale=2.0, ideal=True) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        assert (
            await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME[2] + 3.0)
        ).result == ACCEPTED
        await gcs.recv(
            "HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout_s=10.0, since=gcs.mark()
        )
        await fleet.sleep(1.0)
        async with accel_stream(fleet, gcs, (0.0, 0.0, 0.0), hz=20.0):
            await fleet.sleep(1.1)
            assert (await gcs.command(1, SET_MODE, 1, 6)).result == ACCEPTED
        s0 = fleet.vehicles[0].state
        async with accel_stream(fleet, gcs, (1.0, 0.0, 0.0), hz=20.0):
            await fleet.sleep(2.0)
        s1 = fleet.vehicles[0].state
        dt = s1.time - s0.time
        # Lagged double integrator from rest: v = a (t - tau (1 - exp(-t / tau))). Tolerance 15%:
        # setpoints land on 10 ms scheduler ticks and the stream starts/stops on loop timing.
        expected_v = 1.0 * (dt - 0.15 * (1 - math.exp(-dt / 0.15)))
        assert s1.velocity[0] - s0.velocity[0] == pytest.approx(expected_v, rel=0.15)
        assert s1.position[0] - s0.position[0] == pytest.approx(dt**2 / 2 - 0.15 * dt, rel=0.2)
        assert abs(s1.position[1] - s0.position[1]) < 0.05
        assert abs(s1.position[2] - s0.position[2]) < 0.1  # afz = 0 holds altitude


async def test_takeoff_climbs_to_amsl_altitude_then_land_disarms() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        ack = await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME[2] + 5.0)
        assert ack.result == ACCEPTED
        hb = await gcs.recv("HEARTBEAT", since=gcs.mark())
        assert hb.custom_mode == custom_mode_of("AUTO.TAKEOFF")
        await fleet.sleep(1.5)
        climb = -fleet.vehicles[0].state.velocity[2]
        assert 1.2 < climb <= 1.55  # MPC_TKO_SPEED = 1.5 m/s
        await gcs.recv("HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout_s=5.0)
        await fleet.sleep(1.0)
        s = fleet.vehicles[0].state
        assert s.position[2] == pytest.approx(-5.0, abs=0.15)
        assert s.mode == "AUTO.LOITER" and s.armed and not s.landed
        ess = await gcs.recv("EXTENDED_SYS_STATE")
        assert ess.landed_state == 2  # MAV_LANDED_STATE_IN_AIR

        assert (await gcs.command(1, LAND)).result == ACCEPTED
        await fleet.sleep(2.0)
        assert fleet.vehicles[0].state.velocity[2] == pytest.approx(0.7, abs=0.1)
        ess = await gcs.recv("EXTENDED_SYS_STATE")
        assert ess.landed_state == 4  # LANDING
        await gcs.recv("HEARTBEAT", lambda m: not m.base_mode & 128, timeout_s=5.0)
        s = fleet.vehicles[0].state
        assert s.landed and not s.armed and s.position[2] == 0.0
        assert s.mode == "AUTO.LAND"


async def test_takeoff_with_nan_altitude_uses_mis_takeoff_alt() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        await gcs.recv(
            "HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout_s=5.0, since=gcs.mark()
        )
        assert fleet.vehicles[0].state.position[2] == pytest.approx(-2.5, abs=0.15)


async def test_takeoff_below_mis_takeoff_alt_is_raised_to_it_with_a_statustext() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        mark = gcs.mark()
        # param7 = 10 is AMSL on PX4: far below home, so PX4 climbs to its minimum instead.
        ack = await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 10.0)
        assert ack.result == ACCEPTED
        text = await gcs.recv("STATUSTEXT", lambda m: "minimum takeoff" in m.text, since=mark)
        assert "2.50 m" in text.text
        await gcs.recv(
            "HEARTBEAT", lambda m: m.custom_mode == LOITER, timeout_s=5.0, since=gcs.mark()
        )
        assert fleet.vehicles[0].state.position[2] == pytest.approx(-2.5, abs=0.15)


async def test_takeoff_refused_while_disarmed() -> None:
    async with px4() as (fleet, gcs):
        ack = await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME[2] + 5)
        assert ack.result == DENIED
        assert fleet.vehicles[0].state.mode == "AUTO.LOITER"


async def test_global_and_local_positions_agree() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME[2] + 4.0)
        await fleet.sleep(1.0)
        mark = gcs.mark()
        g = await gcs.recv("GLOBAL_POSITION_INT", since=mark)
        loc = await gcs.recv(
            "LOCAL_POSITION_NED", lambda m: m.time_boot_ms == g.time_boot_ms, since=mark
        )
        n, e, d = geodetic_to_ned(HOME, g.lat / 1e7, g.lon / 1e7, g.alt / 1000.0)
        assert (n, e, d) == pytest.approx((loc.x, loc.y, loc.z), abs=0.02)  # 1e-7 deg ~ 1 cm
        assert g.relative_alt / 1000.0 == pytest.approx(-loc.z, abs=0.002)
        assert g.vz / 100.0 == pytest.approx(loc.vz, abs=0.01)
        assert loc.z < -0.5


async def test_autopilot_version_on_request() -> None:
    async with px4() as (_, gcs):
        for command, param in ((512, 148), (520, 1)):
            mark = gcs.mark()
            ack = await gcs.command(1, command, param)
            assert ack.result == ACCEPTED
            v = await gcs.recv("AUTOPILOT_VERSION", since=mark)
            assert v.capabilities & 8192  # MAV_PROTOCOL_CAPABILITY_MAVLINK2
            assert v.capabilities & 128  # SET_POSITION_TARGET_LOCAL_NED
            assert v.capabilities & 16  # PX4 encodes integer params bytewise
            assert v.flight_sw_version >> 24 == 1
        mark = gcs.mark()
        ack = await gcs.command(1, 512, 242)  # HOME_POSITION
        home = await gcs.recv("HOME_POSITION", since=mark)
        assert ack.result == ACCEPTED
        assert (home.latitude, home.longitude) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7))
        assert (await gcs.command(1, 512, 9999)).result == UNSUPPORTED


async def test_px4_streams_telemetry_unasked() -> None:
    async with px4(time_scale=1.0) as (_, gcs):
        types = {m.get_type() for m in await gcs.collect(1.2)}
    assert {
        "SYS_STATUS",
        "ATTITUDE",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "EXTENDED_SYS_STATE",
        "BATTERY_STATUS",
        "GPS_RAW_INT",
        "HEARTBEAT",
    } <= types


async def test_setpoints_apply_only_in_offboard_and_position_targets_are_tracked() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        await gcs.command(1, TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME[2] + 3.0)
        await fleet.wait_until(lambda: fleet.vehicles[0].state.mode == "AUTO.LOITER", 10.0)
        await fleet.sleep(1.0)
        position_only = 3576  # SET_POSITION_TARGET_LOCAL_NED type_mask: x, y, z only
        for _ in range(15):  # in AUTO.LOITER: ignored
            gcs.send_setpoint(1, position_only, pos=(4.0, -2.0, -6.0))
            await fleet.sleep(0.1)
        s = fleet.vehicles[0].state
        assert math.dist(s.position, (0.0, 0.0, -3.0)) < 0.1
        assert (await gcs.command(1, SET_MODE, 1, 6)).result == ACCEPTED
        for _ in range(80):
            gcs.send_setpoint(1, position_only, pos=(4.0, -2.0, -6.0))
            await fleet.sleep(0.1)
        s = fleet.vehicles[0].state
        assert math.dist(s.position, (4.0, -2.0, -6.0)) < 0.1
        assert math.sqrt(sum(c * c for c in s.velocity)) < 0.1


async def test_command_int_works_like_command_long() -> None:
    async with px4(time_scale=4.0) as (fleet, gcs):
        await gcs.command(1, ARM, 1)
        mark = gcs.mark()
        # COMMAND_INT NAV_TAKEOFF: x/y are lat/lon * 1e7 (0 = here), z the AMSL altitude.
        gcs.conn.mav.command_int_send(
            1, 1, 0, TAKEOFF, 0, 0, 0, 0, 0, math.nan, 0, 0, HOME[2] + 3.0
        )
        ack = await gcs.recv("COMMAND_ACK", lambda m: m.command == TAKEOFF, since=mark)
        assert ack.result == ACCEPTED
        await fleet.wait_until(lambda: fleet.vehicles[0].state.mode == "AUTO.LOITER", 10.0)
        assert fleet.vehicles[0].state.position[2] == pytest.approx(-3.0, abs=0.15)
        mark = gcs.mark()
        gcs.conn.mav.command_int_send(1, 1, 0, SET_MODE, 0, 0, 1, 4, 6, 0, 0, 0, 0)  # AUTO.LAND
        ack = await gcs.recv("COMMAND_ACK", lambda m: m.command == SET_MODE, since=mark)
        assert ack.result == ACCEPTED
        assert fleet.vehicles[0].state.mode == "AUTO.LAND"
