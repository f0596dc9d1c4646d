"""The bridge flying the real stub vehicles (sim_sitl_stub) over real UDP sockets.

The acceleration profile (+1 m/s² north for 2 s, then -1 m/s² for 2 s, then 0 for 1 s, simulated
time) goes out through ``Bridge.send_acceleration``. Each stub records every setpoint it receives
with the physics time from which it acts (``StubVehicle.setpoint_log``); the test checks that
every setpoint arrived with the values and type_mask sent, then compares the position the bridge
reports (GLOBAL_POSITION_INT -> fleet NED) with the double integrator behind the stub's
first-order acceleration lag (tau = StubConfig.tau_s) fed with those setpoints, integrated from
the bridge's measured state at the start of the profile. Using the arrival times (not the send
times) keeps the test independent of how busy the machine is: on a loaded machine a datagram can
reach the stub several scheduler ticks after it was sent, which shifts the motion by up to
du * delay * (time remaining) and is no fault of the bridge.
"""

import asyncio
import itertools
import math
import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest
from conftest import until
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import Bridge, BridgeConfig, BridgeEvent

sim = pytest.importorskip("sim_sitl_stub")
StubConfig, StubFleet, free_udp_base_port = sim.StubConfig, sim.StubFleet, sim.free_udp_base_port

TIME_SCALE = 2.0
RATE_HZ = 15.0           # setpoints per simulated second
ALT_M = 5.0
# Tolerances: the stub's physics runs in steps of 1 / physics_hz, so a setpoint acts up to one
# step after its recorded time (du * step * time remaining, summed over the profile's steps);
# the rest is the model residual (1 ms Euler here vs the stub's exact step, position telemetry
# rounded to 1e-7 deg / 1 mm, read up to one telemetry period late while nearly at rest):
# observed ~1-2 cm and ~0.005 m/s.
RESIDUAL_POS_M = 0.05
RESIDUAL_VEL = 0.02


def _cfg(**kw) -> StubConfig:
    # The ideal lag: this is a test of the link, the model below is the stub's --ideal one.
    return StubConfig(time_scale=TIME_SCALE, ready_after_s=0.5, ideal=True, **kw)


def _free_udp_port() -> int:
    return free_udp_base_port(1)


async def _arm_all(bridge: Bridge, ids: list[int]) -> None:
    # The stubs refuse arming until their simulated estimator is ready: retry what was refused.
    pending = list(ids)
    deadline = time.monotonic() + 10
    while pending:
        outs = await bridge.for_all("arm", pending)
        pending = [s for s, o in outs.items() if not o.ok]
        assert time.monotonic() < deadline, f"arming refused: {outs}"
        if pending:
            await asyncio.sleep(0.2)


async def _take_off(bridge: Bridge, fleet: StubFleet, ids: list[int]) -> None:
    ap = {s: bridge.vehicles[s].autopilot for s in ids}
    guided = [s for s in ids if ap[s] == "ardupilot"]
    if guided:  # ArduCopter takes off only in GUIDED, armed
        outs = await bridge.for_all("set_offboard", guided)
        assert all(o.ok for o in outs.values()), outs
    await _arm_all(bridge, ids)
    outs = await bridge.for_all("takeoff", ids, altitude_m=ALT_M)
    assert all(o.ok for o in outs.values()), outs
    await until(lambda: all(bridge.vehicles[s].relative_alt is not None
                             and bridge.vehicles[s].relative_alt > ALT_M - 0.3 for s in ids),
                 40 / TIME_SCALE + 10, "the climb to take-off altitude")
    await fleet.sleep(1.0)


async def _stream(bridge: Bridge, fleet: StubFleet, ids: list[int], accel, duration_s: float,
                  log: list[tuple[float, float]] | None = None) -> None:
    """Send accel(t) (north, simulated time since start) to every vehicle at RATE_HZ (sim)."""
    t0 = fleet.time
    while (t := fleet.time - t0) < duration_s:
        a = accel(t)
        for s in ids:
            bridge.send_acceleration(s, (a, 0.0, 0.0))
        if log is not None:
            log.append((fleet.time, a))
        await asyncio.sleep(1.0 / (RATE_HZ * TIME_SCALE))


def _lag_prediction(log: list[tuple[float, float]], t_end: float, tau: float, p0: float,
                    v0: float) -> tuple[float, float]:
    """Position/velocity after the zero-order-held commands in ``log`` pass through
    a' = (u - a) / tau, v' = a, p' = v (Euler at 1 ms, from rest acceleration)."""
    p, v, a = p0, v0, 0.0
    dt = 1e-3
    t = log[0][0]
    k = 0
    while t < t_end:
        while k + 1 < len(log) and log[k + 1][0] <= t:
            k += 1
        u = log[k][1]
        a += (u - a) * dt / tau
        v += a * dt
        p += v * dt
        t += dt
    return p, v


def _velocities(log: list[tuple[float, float]]) -> list[float]:
    """Velocity after each zero-order-held command of ``log`` (no lag), from rest."""
    v, out = 0.0, []
    for (t0, u), (t1, _) in itertools.pairwise(log):
        v += u * (t1 - t0)
        out.append(v)
    return out


def _profile(t: float) -> float:
    return 1.0 if t < 2.0 else (-1.0 if t < 4.0 else 0.0)


def _received_profile(fleet: StubFleet, sysid: int, sent: list[tuple[float, float]]
                      ) -> list[tuple[float, float]]:
    """(physics time, afx) of the last ``len(sent)`` setpoints the stub ``sysid`` received,
    after checking they are exactly what the bridge was asked to send, in order."""
    got = list(fleet.vehicles[sysid - 1].setpoint_log)[-len(sent):]
    assert len(got) == len(sent), (sysid, len(got), len(sent))
    for (_, sp), (_, a) in zip(got, sent, strict=True):
        assert sp.type_mask == 3135, sp
        assert sp.acceleration == (a, 0.0, 0.0) and sp.position == sp.velocity == (None,) * 3
    return [(t, sp.acceleration[0]) for t, sp in got]


async def _fly_profile(bridge: Bridge, fleet: StubFleet, ids: list[int]) -> None:
    # Prime the setpoint stream (PX4 enters OFFBOARD only with one running), then switch.
    await _stream(bridge, fleet, ids, lambda t: 0.0, 1.0)
    px4 = [s for s in ids if bridge.vehicles[s].autopilot == "px4"]
    if px4:
        async def keep_streaming() -> None:
            await _stream(bridge, fleet, ids, lambda t: 0.0, 1.0)
        streamer = asyncio.create_task(keep_streaming())
        outs = await bridge.for_all("set_offboard", px4)
        await streamer
        assert all(o.ok for o in outs.values()), outs
        assert all(bridge.vehicles[s].mode == "OFFBOARD" for s in px4)
    start = {s: bridge.vehicles[s] for s in ids}
    sent: list[tuple[float, float]] = []
    await _stream(bridge, fleet, ids, _profile, 5.0, sent)
    rates = {s: bridge.vehicles[s].setpoint_rate_hz for s in ids}
    await fleet.sleep(0.2)  # the last setpoints reach the stubs, telemetry catches up
    t_end = fleet.time
    step_s = 1.0 / fleet.config.physics_hz
    for s in ids:
        log = _received_profile(fleet, s, sent)
        steps = [log[0]]  # the first profile setpoint: +1 after the zero-acceleration priming
        steps += [(t, u - log[k][1]) for k, (t, u) in enumerate(log[1:]) if u != log[k][1]]
        assert len(steps) == 3  # +1, -2, +1 m/s²
        pos_tol = RESIDUAL_POS_M + step_s * sum(abs(du) * (t_end - t) for t, du in steps)
        vel_tol = RESIDUAL_VEL + step_s * sum(abs(du) for _, du in steps)
        st = bridge.vehicles[s]
        p_pred, v_pred = _lag_prediction(log, t_end, fleet.config.tau_s, start[s].position[0],
                                         start[s].velocity[0])
        assert st.position[0] == pytest.approx(p_pred, abs=pos_tol), (s, st.position, p_pred)
        assert st.velocity[0] == pytest.approx(v_pred, abs=vel_tol), (s, st.velocity, v_pred)
        # The double integrator without the lag (the profile as received; about 4 m) is within
        # tau * v_max of it, the brief's simpler bound.
        p_ideal, _ = _lag_prediction(log, t_end, 1e-3, start[s].position[0],
                                     start[s].velocity[0])
        v_max = max(abs(v) for v in _velocities(log))
        assert st.position[0] == pytest.approx(p_ideal, abs=fleet.config.tau_s * v_max + pos_tol)
        assert 3.5 < p_ideal - start[s].position[0] < 5.0
        assert st.position[1] == pytest.approx(start[s].position[1], abs=0.1)
        assert -st.position[2] == pytest.approx(-start[s].position[2], abs=0.3)
        assert rates[s] > 2.0


async def _land(bridge: Bridge, ids: list[int]) -> None:
    outs = await bridge.for_all("land", ids)
    assert all(o.ok for o in outs.values()), outs
    await until(lambda: all(bridge.vehicles[s].landed_state == "on_ground"
                             and not bridge.vehicles[s].armed for s in ids),
                 30 / TIME_SCALE + 10, "landing and disarm")


def _check_fleet_frame(bridge: Bridge, fleet: StubFleet, *, origin_is_home0: bool) -> None:
    """Vehicle i's home is i * spacing east of vehicle 0's: the common frame must show that,
    relative to vehicle 0 always, absolutely when the fleet origin is vehicle 0's home."""
    snap = bridge.snapshot()
    b0, t0 = snap[1].position, fleet.vehicles[0].state.position
    for i, v in enumerate(fleet.vehicles):
        st = snap[v.sysid]
        true = v.state.position  # local NED about its own home
        east_home = i * fleet.config.spacing_m
        rel = (st.position[0] - b0[0], st.position[1] - b0[1] - east_home, st.position[2] - b0[2])
        assert rel == pytest.approx((true[0] - t0[0], true[1] - t0[1], true[2] - t0[2]), abs=0.1)
        if origin_is_home0:
            assert st.position[0] == pytest.approx(true[0], abs=0.1)
            assert st.position[1] - east_home == pytest.approx(true[1], abs=0.1)
            assert st.position[2] == pytest.approx(true[2], abs=0.1)


@pytest.mark.timeout(120)
async def test_eight_vehicles_on_one_link() -> None:
    port = _free_udp_port()
    async with StubFleet(8, _cfg(), gcs_port=port) as fleet, \
            Bridge(BridgeConfig(links=(f"udpin://127.0.0.1:{port}",),
                                origin=fleet.config.home)) as bridge:
        ids = await bridge.wait_for_vehicles(8, timeout_s=10)
        assert ids == list(range(1, 9))
        assert {bridge.vehicles[s].autopilot for s in ids} == {"px4"}
        await _take_off(bridge, fleet, ids)
        _check_fleet_frame(bridge, fleet, origin_is_home0=True)
        await _fly_profile(bridge, fleet, ids)
        _check_fleet_frame(bridge, fleet, origin_is_home0=True)
        await _land(bridge, ids)
        stats = bridge.stats()
        assert stats.total.bad_crc == 0 and stats.total.parse_errors == 0
        assert stats.links[f"udpin://127.0.0.1:{port}"].peers == 8


@pytest.mark.timeout(120)
async def test_eight_vehicles_on_eight_links_mixed_autopilots() -> None:
    base = free_udp_base_port(8)
    aps = ["px4", "ardupilot"] * 4
    async with StubFleet(8, _cfg(), base_port=base, autopilots=aps) as fleet, \
            Bridge(BridgeConfig(links=tuple(f"udpin://127.0.0.1:{base + i}" for i in range(8)))
                   ) as bridge:
        ids = await bridge.wait_for_vehicles(8, timeout_s=10)
        assert ids == list(range(1, 9))
        assert [bridge.vehicles[s].autopilot for s in ids] == aps
        # No configured origin: the first vehicle's position became the fleet origin.
        assert bridge.origin is not None
        await _take_off(bridge, fleet, ids)
        _check_fleet_frame(bridge, fleet, origin_is_home0=False)
        await _fly_profile(bridge, fleet, ids)
        _check_fleet_frame(bridge, fleet, origin_is_home0=False)
        await _land(bridge, ids)
        for i, s in enumerate(ids):
            assert bridge.vehicles[s].link == f"udpin://127.0.0.1:{base + i}"


LOST_SLACK_S = 1.5       # link loss declared within this long after the 3 s timeout


@pytest.mark.timeout(120)
async def test_link_loss_and_setpoint_loss_failsafes() -> None:
    port = _free_udp_port()
    async with StubFleet(3, _cfg(), gcs_port=port, autopilots=["px4", "px4", "ardupilot"]
                         ) as fleet, \
            Bridge(BridgeConfig(links=(f"udpin://127.0.0.1:{port}",))) as bridge:
        events = bridge.subscribe()
        ids = await bridge.wait_for_vehicles(3, timeout_s=10)
        await _take_off(bridge, fleet, ids)
        await _stream(bridge, fleet, ids, lambda t: 0.0, 1.0)
        task = asyncio.create_task(_stream(bridge, fleet, ids, lambda t: 0.0, 1.0))
        assert (await bridge.set_offboard(2)).ok
        await task
        # Vehicle 1 (index 0) goes silent while the others keep flying on setpoints.
        t_stop = time.monotonic()
        await fleet.stop_vehicle(0)
        # Long enough (simulated) to outlast the 3 s (wall) heartbeat timeout.
        streaming = asyncio.create_task(
            _stream(bridge, fleet, [2, 3], lambda t: 0.15, 5.0 * TIME_SCALE))
        lost: BridgeEvent | None = None
        while lost is None:
            ev = await asyncio.wait_for(events.get(), timeout=5.0)
            if ev.kind == "link_lost":
                lost = ev
        assert lost.sysid == 1
        # Marked lost once its heartbeat is 3 s old (not earlier), a housekeeping tick (0.1 s)
        # later; its last heartbeat came before the stop. The slack is for a loaded machine
        # (two suites at once on 2 cores delayed the housekeeping tick past 0.5 s).
        assert 3.0 <= lost.data["heartbeat_age_s"] < 3.0 + LOST_SLACK_S
        # Timed where the bridge published it: this test's own wake-up on a loaded machine is
        # not the bridge's latency.
        assert lost.t - t_stop < 3.0 + LOST_SLACK_S
        assert bridge.vehicles[1].lost and not bridge.vehicles[2].lost
        assert not streaming.done()
        before = {s: bridge.vehicles[s].last_position_time for s in (2, 3)}
        await asyncio.sleep(0.3)
        for s in (2, 3):
            assert bridge.vehicles[s].last_position_time > before[s]  # telemetry keeps coming
        await streaming
        for s in (2, 3):
            assert bridge.vehicles[s].velocity[0] > 0.5               # and they followed setpoints
            assert bridge.vehicles[s].mode in ("OFFBOARD", "GUIDED")
        # Setpoints stop: PX4 falls back to Hold after COM_OF_LOSS_T (1 s); ArduPilot drops the
        # acceleration target after GUID_TIMEOUT (3 s) and hovers.
        t_quiet = fleet.time
        await until(lambda: bridge.vehicles[2].mode == "AUTO.LOITER", 3.0,
                     "PX4 leaving OFFBOARD")
        assert fleet.time - t_quiet >= 1.0 - 0.2
        await fleet.sleep(3.0 + 2.0)
        ap = bridge.vehicles[3]
        assert ap.mode == "GUIDED"
        assert math.hypot(*ap.velocity[:2]) < 0.15, ap.velocity
        assert ap.landed_state == "in_air"
        assert bridge.vehicles[3].setpoint_rate_hz == 0.0


def _command_frame(target: int, command: int, p1: float, p2: float = 0.0,
                   key: bytes | None = None) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=200, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return mavlink.MAVLink_command_long_message(target, 1, command, 0, p1, p2, 0, 0, 0, 0,
                                                0).pack(mav)


@pytest.mark.timeout(60)
async def test_signed_link_between_bridge_and_stubs() -> None:
    """MAVLink 2 signing end to end: the bridge and vehicle 1 share a key, vehicle 2 has another.
    Only vehicle 1 is found and commanded; frames unsigned or signed with another key change
    nothing on either stub and do not take over where it sends."""
    key = bytes(range(100, 132))
    base = free_udp_base_port(2)
    good = StubFleet(1, _cfg(signing_key=key), base_port=base)
    wrong = StubFleet(1, _cfg(signing_key=bytes(32)), base_port=base + 1)
    async with good, wrong, Bridge(BridgeConfig(
            links=(f"udpin://127.0.0.1:{base}", f"udpin://127.0.0.1:{base + 1}"),
            signing_key=key)) as bridge:
        assert await bridge.wait_for_vehicles(1, timeout_s=10) == [1]
        await good.sleep(1.0)  # the wrong-key vehicle has had time to be heard too
        assert list(bridge.vehicles) == [1]
        stats = bridge.stats()
        assert stats.links[f"udpin://127.0.0.1:{base + 1}"].signature_rejected > 0
        assert stats.links[f"udpin://127.0.0.1:{base}"].signature_rejected == 0
        await _arm_all(bridge, [1])  # the stub verified the bridge's signed commands
        assert good.vehicles[0].state.armed
        # An intruder: arm the other vehicle with the bridge's key, disarm ours unsigned.
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as intruder:
            intruder.bind(("127.0.0.1", 0))
            intruder.sendto(_command_frame(1, 400, 1.0, key=key),
                            wrong.vehicles[0].local_address)
            intruder.sendto(_command_frame(1, 400, 0.0, 21196.0), good.vehicles[0].local_address)
            await good.sleep(0.5)
        assert good.vehicles[0].state.armed and not wrong.vehicles[0].state.armed
        assert good.vehicles[0].gcs_address == bridge.links[0].transport.local_address[:2]
        assert wrong.vehicles[0].gcs_address == ("127.0.0.1", base + 1)


async def test_a_signed_vehicle_whose_clock_is_five_minutes_behind_joins() -> None:
    """Its first frames are refused (a new stream more than a minute behind: the spec's replay
    protection); the bridge sends it its signed heartbeat anyway, the stub takes the newer
    timestamp from it as the spec says (pymavlink does), and then joins."""
    from mavlink_bridge.signature import signing_timestamp

    key = bytes(range(7, 39))
    port = _free_udp_port()
    late = StubFleet(1, _cfg(signing_key=key), base_port=port)
    late.vehicles[0].mav.signing.timestamp = signing_timestamp() - 5 * 60 * 100_000
    async with late, Bridge(BridgeConfig(links=(f"udpin://127.0.0.1:{port}",),
                                         signing_key=key)) as bridge:
        assert await bridge.wait_for_vehicles(1, timeout_s=20) == [1]
        stats = bridge.stats().links[f"udpin://127.0.0.1:{port}"]
        assert stats.bad_signature > 0          # it was behind at first
        await _arm_all(bridge, [1])             # and now accepts the bridge's signed commands
        assert late.vehicles[0].state.armed
