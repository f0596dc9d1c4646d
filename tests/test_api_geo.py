"""Latitude/longitude at the API edge (service/api/geo.py, mission.py, obstacles.py): waypoints,
obstacles and QGC .plan missions converted once to fleet NED with the bridge's conversion; 409
while the fleet origin is unknown."""

from __future__ import annotations

import asyncio

import httpx
import pytest
from api_support import ORIGIN, http_fixture, live_fixture, live_service
from test_qgc_plan import SQUARE, item, plan

from mavlink_bridge.frames import LocalTangentPlane
from service.mission.qgc_plan import parse_plan
from service.serve_cli import apply_mission_plan

PLANE = LocalTangentPlane.from_origin(ORIGIN)


live = live_fixture()
http = http_fixture(10)


def test_mission_waypoints_in_lat_lon_relative_and_amsl(http):
    body = {"type": "waypoints", "altitude_m": 10, "waypoints": [
        {"lat": 47.3980, "lon": 8.5456, "alt": 10, "speed": 2},
        {"lat": 47.3980, "lon": 8.5462, "alt": 500.0, "alt_ref": "amsl", "speed": 3},
        {"position": [0, 0, -10], "speed": 1}]}
    r = http.put("/api/mission", json=body)
    assert r.status_code == 200, r.text
    wps = r.json()["mission"]["waypoints"]
    assert wps[0]["position"] == pytest.approx(PLANE.to_ned(47.3980, 8.5456, ORIGIN[2] + 10))
    assert wps[1]["position"] == pytest.approx(PLANE.to_ned(47.3980, 8.5462, 500.0))
    assert wps[1]["position"][2] == pytest.approx(-12.0)
    assert wps[2]["position"] == [0, 0, -10] and [w["speed"] for w in wps] == [2, 3, 1]


@pytest.mark.parametrize("bad", [
    {"lat": 47.398, "lon": 8.5456, "speed": 2},                         # no alt
    {"lat": 47.398, "lon": 8.5456, "alt": 5, "position": [0, 0, -5], "speed": 2},
    {"lat": 91, "lon": 8.5456, "alt": 5, "speed": 2},
    {"lat": 48.5, "lon": 8.5456, "alt": 5, "speed": 2},                 # 122 km away
])
def test_bad_lat_lon_waypoints_are_422(http, bad):
    before = http.get("/api/mission").json()["mission"]
    body = {"type": "waypoints", "altitude_m": 10,
            "waypoints": [{"position": [0, 0, -10], "speed": 1}, bad]}
    r = http.put("/api/mission", json=body)
    assert r.status_code == 422
    assert any(e["loc"][:3] == ["body", "waypoints", 1] for e in r.json()["detail"]), r.text
    assert http.get("/api/mission").json()["mission"] == before


def test_obstacles_in_lat_lon(http):
    r = http.post("/api/obstacles", json={"kind": "cylinder", "center_geo": [47.3979, 8.5458],
                                          "radius": 2, "alt_min": 0, "alt_max": 30})
    assert r.status_code == 201, r.text
    made = r.json()
    assert made["center"] == pytest.approx(PLANE.to_ned(47.3979, 8.5458, ORIGIN[2])[:2])
    assert (made["z_min"], made["z_max"]) == pytest.approx((-30.0, 0.0))
    tri = [[47.3979, 8.5458], [47.3981, 8.5458], [47.3980, 8.5461]]
    r = http.put(f"/api/obstacles/{made['id']}",
                 json={"kind": "prism", "vertices_geo": tri, "alt_max": 518, "alt_ref": "amsl"})
    assert r.status_code == 200, r.text
    moved = r.json()
    for got, (lat, lon) in zip(moved["vertices"], tri, strict=True):
        assert got == pytest.approx(PLANE.to_ned(lat, lon, ORIGIN[2])[:2])
    assert moved["z_min"] == pytest.approx(-30.0) and moved["z_max"] is None
    r = http.post("/api/obstacles", json={"kind": "cylinder", "center": [1, 2],
                                          "center_geo": [47.3979, 8.5458], "radius": 2})
    assert r.status_code == 422 and "not both" in r.text
    http.delete(f"/api/obstacles/{made['id']}")


def test_put_mission_with_a_qgc_plan(http):
    r = http.put("/api/mission", json={"plan": SQUARE})
    assert r.status_code == 200, r.text
    m = r.json()["mission"]
    assert m["type"] == "waypoints" and m["end"] == "land" and m["altitude_m"] == 15
    assert m["waypoints"][0]["position"] == pytest.approx(
        PLANE.to_ned(47.3980, 8.5456, ORIGIN[2] + 20))
    r = http.put("/api/mission", json={"plan": SQUARE, "altitude_m": 8, "end": "hold"})
    assert r.json()["mission"]["end"] == "hold" and r.json()["mission"]["altitude_m"] == 8
    survey = plan(item(16, 47.398, 8.5456), {"type": "ComplexItem", "complexItemType": "survey"})
    r = http.put("/api/mission", json={"plan": survey})
    assert r.status_code == 422
    detail = r.json()["detail"][0]
    assert detail["loc"] == ["body", "plan", "mission", "items", 1]
    assert "ComplexItem (survey)" in detail["msg"]
    r = http.put("/api/mission", json={"plan": SQUARE, "waypoints": [
        {"position": [0, 0, -5], "speed": 1}]})
    assert r.status_code == 422 and "not both" in r.text
    r = http.put("/api/mission", json={"plan": SQUARE, "type": "case2"})
    assert r.status_code == 422 and "waypoints mission" in r.text


def test_serve_mission_plan_applied_once_the_origin_is_known(live, http):
    fut = asyncio.run_coroutine_threadsafe(
        apply_mission_plan(live.runtime, parse_plan(SQUARE), poll_s=0.01), live.loop)
    fut.result(10)
    m = http.get("/api/mission").json()["mission"]
    assert m["end"] == "land" and len(m["waypoints"]) == 3


def test_lat_lon_without_a_fleet_origin_is_409(tmp_path):
    with live_service(tmp_path, origin=None) as svc, httpx.Client(base_url=svc.base_url,
                                                                   timeout=10) as c:
        wp = {"lat": 47.398, "lon": 8.5456, "alt": 5, "speed": 2}
        r = c.put("/api/mission", json={"type": "waypoints", "altitude_m": 5,
                                        "waypoints": [wp, wp]})
        assert r.status_code == 409 and "fleet origin is not known" in r.json()["detail"]
        r = c.post("/api/obstacles", json={"kind": "cylinder", "center_geo": [47.39, 8.54],
                                           "radius": 1})
        assert r.status_code == 409
        r = c.put("/api/mission", json={"plan": SQUARE})
        assert r.status_code == 409
        # NED still works
        r = c.post("/api/obstacles", json={"kind": "cylinder", "center": [3, 4], "radius": 1})
        assert r.status_code == 201
        # serve --mission waits for the origin instead of failing
        task = asyncio.run_coroutine_threadsafe(
            apply_mission_plan(svc.runtime, parse_plan(SQUARE), poll_s=0.01), svc.loop)
        assert not task.done()
        task.cancel()
