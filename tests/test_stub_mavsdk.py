"""MAVSDK (libmavsdk 4.x native binding) as an independent client of a PX4 stub vehicle.

What MAVSDK sends here and the stub answers: HEARTBEAT (GCS), PING, COMMAND_LONG
REQUEST_MESSAGE for AUTOPILOT_VERSION (148) and HOME_POSITION (242), SET_MESSAGE_INTERVAL for
EXTENDED_SYS_STATE, ARM_DISARM, NAV_TAKEOFF (param7 NaN), DO_SET_MODE (OFFBOARD / Hold),
NAV_LAND, PARAM_REQUEST_READ / PARAM_SET and SET_POSITION_TARGET_LOCAL_NED (type_mask 3135).

OFFBOARD follows PX4's rule (offboardCheck.cpp): the mode is allowed once the last setpoint is
younger than COM_OF_LOSS_T. MAVSDK 4.1 starts re-sending a setpoint at ~20 Hz from the first
``set_*()`` call, so its own example pattern (one ``set_acceleration_ned``, then ``start()``)
works, as on PX4; ``test_mavsdk_one_set_then_start_enters_offboard`` checks exactly that.
"""

import asyncio
import contextlib
import math

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission_raw import MissionItem
from mavsdk.plugins.offboard import AccelerationNed
from mavsdk.plugins.telemetry import FlightMode, LandedState

from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port

pytestmark = pytest.mark.timeout(90)

TAU = 0.15


@contextlib.asynccontextmanager
async def _connected(port: int):  # type: ignore[no-untyped-def]
    """MAVSDK as a ground station on the stub's UDP ``port``, yielding the autopilot it found;
    destroyed on exit (also when the test fails)."""
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(5.0)
        assert system is not None, "MAVSDK found no autopilot"
        yield system
    finally:
        mavsdk.destroy()
        await asyncio.sleep(0)


async def eventually(fleet: StubFleet, check, timeout_s: float, what: str):  # type: ignore[no-untyped-def]
    """Await ``check()`` (a coroutine factory) until truthy, within simulated ``timeout_s``."""
    deadline = fleet.time + timeout_s
    while True:
        value = await check()
        if value:
            return value
        if fleet.time > deadline:
            raise AssertionError(f"MAVSDK never saw {what} within {timeout_s} simulated s")
        await fleet.sleep(0.05)


async def test_mavsdk_connects_arms_takes_off_flies_offboard_and_lands() -> None:
    port = free_udp_base_port(1)
    config = StubConfig(autopilot="px4", ready_after_s=1.0, time_scale=2.0, ideal=True)
    home = config.home
    async with StubFleet(1, config, base_port=port) as fleet, _connected(port) as system:
        assert await system.get_system_id() == 1
        telemetry, action, offboard = (
            TelemetryAsync(system),
            ActionAsync(system),
            OffboardAsync(system),
        )
        params, info = ParamAsync(system), InfoAsync(system)
        vehicle = fleet.vehicles[0]

        # Position, armed state and flight mode as MAVSDK sees them.
        async def position_known():  # type: ignore[no-untyped-def]
            p = await telemetry.position()
            return p if math.isfinite(p.latitude_deg) else None

        position = await eventually(fleet, position_known, 3.0, "a position")
        assert position.latitude_deg == pytest.approx(home[0], abs=1e-6)
        assert position.longitude_deg == pytest.approx(home[1], abs=1e-6)
        assert position.absolute_altitude_m == pytest.approx(home[2], abs=0.01)
        assert await telemetry.armed() is False
        assert await eventually(
            fleet, lambda: _is(telemetry.flight_mode(), FlightMode.HOLD), 3.0, "HOLD"
        )

        await fleet.wait_until(lambda: vehicle.autopilot.is_ready(fleet.time), 3.0)
        health = await eventually(
            fleet, lambda: _health_ok(telemetry), 3.0, "health ok (SYS_STATUS pre-arm bit)"
        )
        assert health.is_global_position_ok and health.is_home_position_ok
        assert (await telemetry.home()).latitude_deg == pytest.approx(home[0], abs=1e-6)

        # PARAM protocol through MAVSDK (PX4 bytewise ints) and the info plugin.
        assert await params.get_param_int("MAV_SYS_ID") == 1
        assert await params.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
        await params.set_param_float("COM_OF_LOSS_T", 0.8)
        assert vehicle.autopilot.params.get("COM_OF_LOSS_T") == pytest.approx(0.8)
        assert await action.get_takeoff_altitude() == pytest.approx(2.5)
        version = await info.get_version()
        assert (version.flight_sw_major, version.flight_sw_minor) == (1, 15)

        await action.arm()
        assert await eventually(fleet, telemetry.armed, 2.0, "armed")

        await action.takeoff()  # MIS_TAKEOFF_ALT = 2.5 m
        assert await eventually(fleet, telemetry.in_air, 3.0, "in air")
        await fleet.wait_until(lambda: vehicle.state.mode == "AUTO.LOITER", 10.0)
        await fleet.sleep(1.0)
        pv = await telemetry.position_velocity_ned()
        assert pv.position.down_m == pytest.approx(-2.5, abs=0.15)
        assert (await telemetry.position()).relative_altitude_m == pytest.approx(2.5, abs=0.15)

        # A GCS that streams for a while before switching works too.
        for _ in range(12):
            await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
            await fleet.sleep(0.1)
        await offboard.start()
        assert await eventually(
            fleet, lambda: _is(telemetry.flight_mode(), FlightMode.OFFBOARD), 2.0, "OFFBOARD"
        )
        s0 = vehicle.state
        v0 = (await telemetry.velocity_ned()).north_m_s
        await offboard.set_acceleration_ned(AccelerationNed(1.0, 0.0, 0.0))
        await fleet.sleep(2.0)
        await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        s1 = vehicle.state
        dt = s1.time - s0.time
        # Lagged double integrator: dv = a (t - tau (1 - exp(-t / tau))). Tolerance 20%: the
        # command changes reach the stub through MAVSDK's 20 Hz resend thread.
        expected_dv = dt - TAU * (1 - math.exp(-dt / TAU))
        assert s1.velocity[0] - s0.velocity[0] == pytest.approx(expected_dv, rel=0.2)
        assert s1.position[0] - s0.position[0] == pytest.approx(dt**2 / 2 - TAU * dt, rel=0.25)
        assert abs(s1.position[1] - s0.position[1]) < 0.05
        assert abs(s1.position[2] - s0.position[2]) < 0.1  # afz = 0 holds altitude
        await fleet.sleep(0.3)
        v1 = (await telemetry.velocity_ned()).north_m_s
        assert v1 - v0 == pytest.approx(expected_dv, rel=0.25)  # what MAVSDK reports

        await offboard.stop()  # PX4 semantics: Hold
        assert await eventually(
            fleet, lambda: _is(telemetry.flight_mode(), FlightMode.HOLD), 2.0, "HOLD"
        )
        await action.land()
        assert await eventually(
            fleet, lambda: _is(telemetry.flight_mode(), FlightMode.LAND), 2.0, "LAND"
        )
        assert await eventually(fleet, lambda: _not(telemetry.armed()), 12.0, "disarmed")
        assert await eventually(
            fleet,
            lambda: _is(telemetry.landed_state(), LandedState.ON_GROUND),
            3.0,
            "on ground",
        )
        s = vehicle.state
        assert s.landed and not s.armed and s.position[2] == 0.0


async def test_mavsdk_one_set_then_start_enters_offboard() -> None:
    """MAVSDK's documented pattern: one set_acceleration_ned(), then offboard.start() at once."""
    port = free_udp_base_port(1)
    config = StubConfig(autopilot="px4", ready_after_s=0.5, time_scale=2.0)
    async with StubFleet(1, config, base_port=port) as fleet, _connected(port) as system:
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        offboard = OffboardAsync(system)
        vehicle = fleet.vehicles[0]
        await fleet.wait_until(lambda: vehicle.autopilot.is_ready(fleet.time), 3.0)
        await eventually(fleet, lambda: _health_ok(telemetry), 3.0, "health ok")
        await action.arm()
        await action.takeoff()
        await fleet.wait_until(lambda: vehicle.state.mode == "AUTO.LOITER", 10.0)

        await offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        await offboard.start()  # no OffboardError: the stub accepted the mode
        assert vehicle.state.mode == "OFFBOARD"
        assert await eventually(
            fleet, lambda: _is(telemetry.flight_mode(), FlightMode.OFFBOARD), 2.0, "OFFBOARD"
        )
        # MAVSDK keeps re-sending on its own, so the vehicle stays in OFFBOARD past
        # COM_OF_LOSS_T without further set_*() calls.
        await fleet.sleep(2.0)
        assert vehicle.state.mode == "OFFBOARD"
        await offboard.stop()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavsdk_mission_raw_uploads_downloads_and_clears(autopilot: str) -> None:
    port = free_udp_base_port(1)
    config = StubConfig(autopilot=autopilot, ready_after_s=0.5)
    home = config.home
    async with StubFleet(1, config, base_port=port) as fleet, _connected(port) as system:
        mission = MissionRawAsync(system)
        items = [
            MissionItem(
                seq, 6, 16, int(seq == 0), 1, 0.0, 0.0, 0.0, math.nan,
                round((home[0] + 1e-4 * seq) * 1e7), round(home[1] * 1e7), 20.0, 0,
            )
            for seq in range(4)
        ]
        await mission.upload_mission(items)
        stored = fleet.vehicles[0].mission.items()
        assert len(stored) == 4
        assert stored[3].x == items[3].x and stored[3].z == 20.0
        back = await mission.download_mission()
        assert [i.x for i in back[1:]] == [i.x for i in items[1:]]
        assert [i.z for i in back[1:]] == [20.0] * 3
        await mission.clear_mission()
        left = fleet.vehicles[0].mission.items()
        assert len(left) == (1 if autopilot == "ardupilot" else 0)  # ArduPilot keeps home


async def _is(awaitable, expected) -> bool:  # type: ignore[no-untyped-def]
    return (await awaitable) == expected


async def _not(awaitable) -> bool:  # type: ignore[no-untyped-def]
    return not await awaitable


async def _health_ok(telemetry):  # type: ignore[no-untyped-def]
    health = await telemetry.health()
    return health if health.is_armable and health.is_local_position_ok else None
