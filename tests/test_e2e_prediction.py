"""End to end: the same lossy, delayed, windy case2 flight with delay compensation off and on.

Stub vehicles over real UDP with 20 % loss and 0.2 s latency each way and a 0.5 m/s wind, the
service driven through REST like an operator. Each flight covers the take-off and the first part
of the cruise (past the first obstacles), sped up. With the fixes planned as if they were the
state now, the fleet flies from where it was 0.2-0.4 s ago and keeps correcting errors that no
longer exist: its formation error grows and oscillates. Predicted over the delay, it tracks.
The comparison is of the mean formation error over the same stretch of the same mission (a
ratio, not a timing), which a loaded machine shifts for both flights alike.
"""

import asyncio
import time

import httpx
import numpy as np
import pytest

from service.config import ServiceConfig
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]

TIME_SCALE = 2.0
# Vehicles with the ideal response (a first-order lag, exact velocity): the drag, dead time and
# velocity noise of the honest stubs, and the service's answers to them (setpoint inversion,
# state estimate), would blur what is compared here, the prediction over the link delay.
LINK = {"latency_s": 0.2, "packet_loss": 0.2, "wind_ned": (0.5, 0.0, 0.0), "seed": 5,
        "ideal": True}
FLY_UNTIL_PROGRESS = 0.35     # of case2's 36 s reference: the horizontal leg past the pillars


async def _flight(delay_compensation: bool, tmp_path) -> dict:
    cfg = ServiceConfig(scenario="case2", time_scale=TIME_SCALE, record=False,
                        record_dir=tmp_path, delay_compensation=delay_compensation,
                        state_estimation=False,   # the comparison is of the prediction alone
                        vehicle_model=False)
    errors: list[float] = []
    async with running_service(cfg, count=4, stub_overrides=LINK) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        deadline = time.monotonic() + 40
        while True:
            vs = (await c.get("/api/fleet")).json()["vehicles"]
            if len(vs) == 4 and all(v["position"] is not None for v in vs):
                break
            assert time.monotonic() < deadline, vs
            await asyncio.sleep(0.1)
        assert (await c.put("/api/mission", json={"type": "case2", "altitude_m": 10})
                ).status_code == 200
        ctl = (await c.get("/api/controller")).json()
        assert ctl["delay_compensation"] is delay_compensation
        assert (await c.post("/api/mission/start")).status_code == 200
        deadline = time.monotonic() + 150
        while True:
            m = (await c.get("/api/mission")).json()
            # The reason first: pytest cuts a long dict's repr before "message".
            assert m["state"] not in ("aborted", "idle"), (m["message"], m["released"],
                                                           m["excluded"], m["elapsed_s"])
            if m["state"] == "flying":
                met = (await c.get("/api/metrics")).json()
                if met["formation_error_m"] is not None:
                    errors.append(met["formation_error_m"])
                if m["progress"] >= FLY_UNTIL_PROGRESS:
                    break
            assert time.monotonic() < deadline, m
            await asyncio.sleep(0.05)
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
    assert len(errors) > 20
    return {"formation_error_m": float(np.mean(errors)), "metrics": met, "fleet": fleet}


async def test_delay_compensation_improves_a_lossy_delayed_flight(tmp_path):
    off = await _flight(False, tmp_path / "off")
    on = await _flight(True, tmp_path / "on")
    # The bridge measured both directions of every link from the autopilots' own time stamps.
    for v in on["fleet"]:
        d = v["delay"]
        assert d["clock_offset_known"] and d["clock_source"] == "timesync", v
        assert 0.1 <= d["uplink_latency_s"] <= 1.0 and 0.1 <= d["latency_s"] <= 1.0, v
    # A 20 % lossy link is not a lost one.
    assert not any(v["link"]["lost"] for v in off["fleet"] + on["fleet"])
    ratio = on["formation_error_m"] / off["formation_error_m"]
    assert ratio < 0.7, (on["formation_error_m"], off["formation_error_m"])
    assert on["metrics"]["collisions"] == 0, on["metrics"]
