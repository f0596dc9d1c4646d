"""End to end: the service flies honest PX4 stubs (drag, dead time, drift, noisy velocity) in
formation, and the identified vehicle model keeps the cruise formation error small.

A straight 18 m leg at 1.5 m/s with the case2 controller and formation (away from its obstacles),
at real time: without the model the PX4-like vehicles trail their slots by ~0.8 m in cruise
(open loop against 1 /s drag); with it the error is a few decimetres. The assertion is on the
RMS over the cruise ticks with a generous bound and no timing: a loaded machine makes late
solves (shifted plans), which cost accuracy but not this much.
"""

import asyncio
import math
import time

import httpx
import pytest

from service.config import ServiceConfig
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(150)]

CRUISE_RMS_BOUND_M = 0.3
ASSEMBLED_M = 0.5
# The leg's start: the reference leaves the hover and speeds up within its acceleration, the
# square already on the leg's heading (the join assembled it there; service.heading turns it
# within the vehicles' limits). Before, the first waypoint next to the fleet's centroid made a
# centimetre leg and the reference jumped to leg speed in one tick: 2.6 m of formation error
# at the start, ~0.9 m for 2.5 s (measured); now 0.33 m at most in the first 3 s.
START_WINDOW_S = 3.0
START_BOUND_M = 0.6
# Cruise: from this long after the square has assembled at leg speed (the vehicles' own lag
# after the reference's acceleration; was 3 s while the start jumped).
CRUISE_AFTER_S = 1.0
LEG = [{"position": [0.0, 7.5, -10.0], "speed": 1.5}, {"position": [-18.0, 7.5, -10.0],
                                                       "speed": 1.5}]


async def fly_the_leg(c: httpx.AsyncClient, rt) -> tuple[list[dict], dict]:
    """Wait for the four positions, fly LEG to its hold; the fleet and metrics at the end."""
    deadline = time.monotonic() + 60.0
    while True:
        vs = (await c.get("/api/fleet")).json()["vehicles"]
        if len(vs) == 4 and all(v["position"] is not None for v in vs):
            break
        assert time.monotonic() < deadline, vs
        await asyncio.sleep(0.2)
    r = await c.put("/api/mission", json={"type": "waypoints", "altitude_m": 10,
                                           "waypoints": LEG})
    assert r.status_code == 200, r.text
    assert (await c.post("/api/mission/start")).status_code == 200
    deadline = time.monotonic() + 100.0
    while rt.mission.state.value != "holding":
        assert rt.mission.state.value != "aborted"
        assert time.monotonic() < deadline, rt.mission.state
        await asyncio.sleep(0.2)
    return (await c.get("/api/fleet")).json()["vehicles"], (await c.get("/api/metrics")).json()


async def test_px4_cruise_formation_error_with_the_vehicle_model(tmp_path) -> None:
    cfg = ServiceConfig(scenario="case2", time_scale=1.0, record=False, record_dir=tmp_path)
    errors: list[tuple[float, float]] = []     # (service s, formation error) at leg speed
    start: list[tuple[float, float]] = []      # the same from the reference leaving the hover
    async with running_service(cfg, count=4, autopilots=["px4"] * 4) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        rt = svc.runtime
        original = rt.loop.on_tick

        def on_tick(report) -> None:
            original(report)
            m = rt.loop.metrics
            speed = math.sqrt(sum(x * x for x in report.ref_velocity or (0.0,)))
            # At leg speed: flying with the reference at 1.5 m/s (not joining or stopping).
            # Flying the mission proper (not a join stage).
            flying = (rt.mission.state.value == "flying"
                      and rt.mission.plan is rt.mission.mission_plan
                      and m.formation_error_m is not None)
            if flying and speed >= 1.35:
                errors.append((report.t, m.formation_error_m))
            if flying and (start or speed > 0.05):
                start.append((report.t, m.formation_error_m))

        rt.loop.on_tick = on_tick
        vehicles, metrics = await fly_the_leg(c, rt)
    assert metrics["collisions"] == 0
    assert errors, "the reference never reached its leg speed"
    t0 = errors[0][0]
    t_assembled = next((t for t, e in errors if e < ASSEMBLED_M), None)
    assert t_assembled is not None and t_assembled - t0 < 10.0, errors[:100]
    leg_start = start[0][0]
    window = [e for t, e in start if t < leg_start + START_WINDOW_S]
    assert max(window) <= START_BOUND_M, [round(e, 2) for e in window]
    cruise = [e for t, e in errors if t >= t_assembled + CRUISE_AFTER_S]
    assert len(cruise) > 50
    rms = math.sqrt(sum(e * e for e in cruise) / len(cruise))
    assert rms <= CRUISE_RMS_BOUND_M, (rms, max(cruise), metrics.get("late_solves"))
    model = vehicles[0]["response_model"]
    assert model["autopilot"] == "px4" and model["used"] is True
    assert model["axes"]["north"]["dead_time_s"] > 0.0


async def test_a_vehicle_without_px4_drag_flown_as_px4_stays_stable(tmp_path) -> None:
    """Ideal stubs (no drag) reporting PX4: inverting PX4's default 1 /s of drag is positive
    velocity feedback (before the online check this flight climbed to 2.9 km). The check rejects
    the default on the axes that move, says so, and the leg is flown to its end."""
    cfg = ServiceConfig(scenario="case2", time_scale=2.0, record=False, record_dir=tmp_path)
    top_speed = 0.0
    worst_altitude_error = 0.0
    async with running_service(cfg, count=4, autopilots=["px4"] * 4,
                               stub_overrides={"ideal": True}) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        rt = svc.runtime
        original = rt.loop.on_tick

        def on_tick(report) -> None:
            nonlocal top_speed, worst_altitude_error
            original(report)
            for st in report.snapshot.values():
                if st.velocity is not None:
                    top_speed = max(top_speed, math.sqrt(sum(x * x for x in st.velocity)))
                if st.position is not None and rt.mission.state.value == "flying":
                    worst_altitude_error = max(worst_altitude_error, abs(st.position[2] + 10.0))

        rt.loop.on_tick = on_tick
        vehicles, metrics = await fly_the_leg(c, rt)
        rejected = {e.get("vehicle") for e in rt.recent_events
                    if e.get("kind") == "vehicle_model" and "rejected" in e.get("message", "")}
    assert metrics["collisions"] == 0
    assert rejected == {1, 2, 3, 4}
    # Bounds for the regression (kilometres, ever faster), not for accuracy: at --time-scale 2
    # on a loaded machine late and truncated solves alone cost metres.
    assert top_speed < 8.0 and worst_altitude_error < 20.0, (top_speed, worst_altitude_error)
    for v in vehicles:
        north = v["response_model"]["axes"]["north"]
        # Rejected, or identified near "flies the command" (which inverts nothing either).
        assert north["check"] == "rejected" or north["drag_per_s"] <= 0.2, north
