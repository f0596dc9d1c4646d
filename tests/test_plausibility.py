"""The plausibility gate: a fix that jumps further than a vehicle can fly is not believed; the
vehicle is marked suspect at once and the state handed on keeps the last trusted fix (issue 8)."""

import asyncio
import time

import pytest
from fake_vehicle import FakeVehicle

from mavlink_bridge import Bridge, BridgeConfig
from mavlink_bridge.frames import LocalTangentPlane
from mavlink_bridge.plausibility import PlausibilityGate, PlausibilityLimits

ORIGIN = (47.397742, 8.545594, 488.0)
DT = 0.05   # 20 Hz fixes


def _fly(gate: PlausibilityGate, t0: float, n: int, p0=(0.0, 0.0, -10.0), v=(2.0, 0.0, 0.0)):
    out = []
    for k in range(n):
        t = t0 + k * DT
        p = (p0[0] + v[0] * k * DT, p0[1] + v[1] * k * DT, p0[2] + v[2] * k * DT)
        out.append(gate.check(p, v, t))
    return out


def test_steady_flight_is_trusted() -> None:
    g = PlausibilityGate()
    assert all(v.trusted and v.event is None for v in _fly(g, 0.0, 200))
    assert not g.suspect and g.rejected == 0


def test_a_forged_jump_is_refused_and_marks_suspect_until_consistent_again() -> None:
    g = PlausibilityGate(PlausibilityLimits(consistent_fixes=5))
    _fly(g, 0.0, 20)
    bad = g.check((128.0, 0.0, -10.0), (2.0, 0.0, 0.0), 20 * DT)
    assert not bad.trusted and bad.event == "suspect" and "position jumped" in bad.detail
    assert g.suspect and g.trusted is not None and g.trusted.position[0] < 5.0
    verdicts = _fly(g, 21 * DT, 5, p0=(2.0 * 21 * DT, 0.0, -10.0))
    assert all(v.trusted for v in verdicts)
    assert [v.event for v in verdicts] == [None] * 4 + ["trusted"]
    assert not g.suspect and g.rejected == 1


def test_velocity_jump_is_refused() -> None:
    g = PlausibilityGate()
    _fly(g, 0.0, 10, v=(0.0, 0.0, 0.0))
    v = g.check((0.0, 0.0, -10.0), (40.0, 0.0, 0.0), 10 * DT)
    assert not v.trusted and v.event == "suspect" and "velocity" in v.detail


def test_interleaved_forger_never_takes_over() -> None:
    g = PlausibilityGate()
    _fly(g, 0.0, 10)
    for k in range(10, 200):
        t = k * DT
        g.check((2.0 * t, 0.0, -10.0), (2.0, 0.0, 0.0), t)                  # the vehicle
        for j in range(3):                                                   # a faster forger
            g.check((100.0 + 0.01 * (3 * k + j), 0.0, -10.0), (0.0, 0.0, 0.0), t + 0.01 * j)
        assert g.trusted is not None and abs(g.trusted.position[0] - 2.0 * t) < 1e-9
    assert g.suspect


def test_a_real_jump_is_believed_once_the_old_track_is_silent() -> None:
    g = PlausibilityGate(PlausibilityLimits(consistent_fixes=5, reanchor_after_s=1.0))
    _fly(g, 0.0, 10, v=(0.0, 0.0, 0.0))
    verdicts = _fly(g, 10 * DT, 30, p0=(50.0, 0.0, -10.0), v=(0.0, 0.0, 0.0))  # EKF reset
    assert verdicts[0].event == "suspect"
    anchored = [i for i, v in enumerate(verdicts) if v.event == "trusted"]
    assert anchored and verdicts[anchored[0]].trusted
    assert (anchored[0] + 1) * DT >= 1.0                  # not before the old track was silent
    assert not g.suspect and g.trusted.position[0] == 50.0


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="v_max"):
        PlausibilityLimits(v_max=float("nan"))
    with pytest.raises(ValueError, match="consistent_fixes"):
        PlausibilityLimits(consistent_fixes=0)


def test_envelope_scales_with_time_scale() -> None:
    a = PlausibilityLimits(time_scale=1.0).envelope(0.1)[0]
    b = PlausibilityLimits(time_scale=10.0).envelope(0.1)[0]
    assert b > a * 5


async def test_forged_fix_from_the_vehicles_own_address_is_not_handed_on() -> None:
    """The attack of issue 8: a position 128 m away, sent from vehicle 1's own address."""
    plane = LocalTangentPlane(*ORIGIN)
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), origin=ORIGIN)) as b:
        events = b.subscribe()
        port = b.links[0].transport.local_address[1]
        fake = await FakeVehicle(1, ("127.0.0.1", port)).open()
        try:
            lat, lon, alt = plane.to_geodetic(5.0, 5.0, -10.0)
            deadline = time.monotonic() + 10
            while b.vehicles.get(1) is None or b.vehicles[1].position is None:
                assert time.monotonic() < deadline, "vehicle 1 not admitted"
                fake.global_position(lat, lon, alt, 10.0)
                await asyncio.sleep(DT)
            for _ in range(5):
                fake.global_position(lat, lon, alt, 10.0)
                await asyncio.sleep(DT)
            flat, flon, falt = plane.to_geodetic(5.0 + 128.0, 5.0, -10.0)
            fake.global_position(flat, flon, falt, 10.0)          # the forgery
            deadline = time.monotonic() + 1.0
            while not b.vehicles[1].suspect:
                assert time.monotonic() < deadline, "not suspect within 1 s"
                await asyncio.sleep(0.01)
            st = b.vehicles[1]
            assert st.position == pytest.approx((5.0, 5.0, -10.0), abs=0.1)
            assert st.rejected_fixes == 1
            kinds = []
            while not events.empty():
                kinds.append(events.get_nowait().kind)
            assert "position_suspect" in kinds
            for _ in range(8):                                     # the vehicle carries on
                fake.global_position(lat, lon, alt, 10.0)
                await asyncio.sleep(DT)
            deadline = time.monotonic() + 3.0
            while b.vehicles[1].suspect:
                assert time.monotonic() < deadline, "still suspect after consistent fixes"
                await asyncio.sleep(0.02)
        finally:
            await fake.close()
