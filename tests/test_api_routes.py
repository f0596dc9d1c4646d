"""REST contract (docs/api.md): shapes, 422 naming the field, 409 saying why, 404."""


import httpx
import pytest

from service.config import ServiceConfig
from service.testing import running_service


@pytest.fixture
async def client(tmp_path, idle_link):
    cfg = ServiceConfig(links=(idle_link,), scenario="case2",
                        record_dir=tmp_path)
    async with running_service(cfg, count=0) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=5) as c:
        yield c


def field_of(response) -> list:
    return [tuple(e["loc"]) for e in response.json()["detail"]]


async def test_mission_get_shape_and_initial_mission_from_scenario(client):
    body = (await client.get("/api/mission")).json()
    assert body["state"] == "idle" and body["allowed"] == ["start", "set"]
    assert body["mission"]["type"] == "case2" and body["mission"]["altitude_m"] == 10.0
    # docs/api.md's keys, plus the additions of docs/service.md
    assert set(body) == {"state", "mission", "progress", "elapsed_s", "message", "allowed",
                         "reference_delay_s", "controlled", "released", "excluded"}
    assert body["reference_delay_s"] == 0.0
    assert body["controlled"] == [] and body["released"] == {} == body["excluded"]


async def test_put_mission_validation_names_the_field(client):
    r = await client.put("/api/mission", json={"type": "waypoints", "altitude_m": -3})
    assert r.status_code == 422 and ("body", "altitude_m") in field_of(r)
    r = await client.put("/api/mission", json={"type": "waypoints", "altitude_m": 5,
                                               "waypoints": [{"position": [1, 2, -5],
                                                              "speed": 1}]})
    assert r.status_code == 422 and field_of(r) == [("body", "waypoints")]
    r = await client.put("/api/mission", json={"type": "spiral", "altitude_m": 5})
    assert r.status_code == 422 and ("body", "type") in field_of(r)
    ok = {"type": "waypoints", "altitude_m": 5, "end": "land",
          "waypoints": [{"position": [0, 0, -5], "speed": 1}, {"position": [9, 0, -5],
                                                                "speed": 2}]}
    r = await client.put("/api/mission", json=ok)
    assert r.status_code == 200 and r.json()["mission"]["end"] == "land"


async def test_commands_in_the_wrong_state_are_409_with_why(client):
    r = await client.post("/api/mission/pause")
    assert r.status_code == 409 and "cannot pause while idle" in r.json()["detail"]
    r = await client.post("/api/mission/start")          # no vehicle connected yet
    assert r.status_code == 409 and "no vehicle" in r.json()["detail"]
    assert (await client.get("/api/mission")).json()["state"] == "idle"
    r = await client.post("/api/replay/pause")
    assert r.status_code == 409


async def test_obstacles_crud(client):
    listed = (await client.get("/api/obstacles")).json()["obstacles"]
    assert {o["id"] for o in listed} >= {"pillar-a", "block", "crosser"}
    assert all(o["source"] == "scenario" for o in listed)
    r = await client.post("/api/obstacles", json={"kind": "cylinder", "center": [4, 5],
                                                  "radius": 0.7, "velocity": [0.5, 0]})
    assert r.status_code == 201
    made = r.json()
    assert made["source"] == "api" and made["id"]
    r = await client.put(f"/api/obstacles/{made['id']}",
                         json={"kind": "prism", "vertices": [[0, 0], [2, 0], [1, 2]]})
    assert r.status_code == 200 and r.json()["kind"] == "prism"
    assert (await client.delete(f"/api/obstacles/{made['id']}")).status_code == 204
    assert (await client.get(f"/api/obstacles/{made['id']}")).status_code == 404
    r = await client.post("/api/obstacles", json={"kind": "cylinder", "radius": 1.0})
    assert r.status_code == 422 and field_of(r) == [("body", "center")]
    r = await client.post("/api/obstacles", json={"kind": "prism", "vertices": [[0, 0], [1, 1]]})
    assert r.status_code == 422 and field_of(r) == [("body", "vertices")]


async def test_controller_partial_update_validated(client):
    ctl = (await client.get("/api/controller")).json()
    assert ctl["avoidance"] == "polyhedral" and ctl["dt"] == pytest.approx(0.1)
    assert set(ctl["methods"]) == {"explicit", "penalty-linear", "log-barrier", "polyhedral"}
    r = await client.put("/api/controller", json={"avoidance": "explicit",
                                                  "weights": {"q_pos": 2.0}})
    assert r.status_code == 200
    assert r.json()["avoidance"] == "explicit" and r.json()["weights"]["q_pos"] == 2.0
    assert r.json()["weights"]["q_vel"] == ctl["weights"]["q_vel"]      # untouched
    r = await client.put("/api/controller", json={"avoidance": "magic"})
    assert r.status_code == 422 and field_of(r) == [("body", "avoidance")]
    r = await client.put("/api/controller", json={"control_horizon": 50})
    assert r.status_code == 422 and "control_horizon" in str(r.json())
    r = await client.put("/api/controller", json={"dt": 0.05})
    assert r.status_code == 422 and field_of(r) == [("body", "dt")]
    r = await client.put("/api/controller", json={"limits": {"a_max": -1}})
    assert r.status_code == 422 and ("body", "limits", "a_max") in field_of(r)
    # What GET returns can be PUT back as it is (every field the core has, e.g. trust_region).
    again = (await client.get("/api/controller")).json()
    r = await client.put("/api/controller", json=again)
    assert r.status_code == 200, r.text
    r = await client.put("/api/controller", json={"avoidance_params": {"trust_region": 0.7}})
    assert r.status_code == 200 and r.json()["avoidance_params"]["trust_region"] == 0.7


async def test_the_nlp_hessian_is_shown_and_switched(client):
    assert (await client.get("/api/controller")).json()["nlp_hessian"] == "method"
    r = await client.put("/api/controller", json={"nlp_hessian": "newton"})
    assert r.status_code == 422 and field_of(r) == [("body", "nlp_hessian")]
    r = await client.put("/api/controller", json={"nlp_hessian": "exact"})
    assert r.status_code == 200 and r.json()["nlp_hessian"] == "exact"
    r = await client.put("/api/controller", json={"avoidance": "log-barrier"})
    assert r.json()["nlp_hessian"] == "exact"                         # a partial update keeps it
    r = await client.put("/api/controller", json={"nlp_hessian": "method"})
    assert r.status_code == 200 and r.json()["nlp_hessian"] == "method"


async def test_delay_compensation_switched_at_run_time(client):
    assert (await client.get("/api/controller")).json()["delay_compensation"] is True
    r = await client.put("/api/controller", json={"delay_compensation": False})
    assert r.status_code == 200 and r.json()["delay_compensation"] is False
    assert r.json()["avoidance"] == "polyhedral"                      # nothing else changed
    r = await client.put("/api/controller", json={"delay_compensation": "sometimes"})
    assert r.status_code == 422 and field_of(r) == [("body", "delay_compensation")]
    assert (await client.get("/api/controller")).json()["delay_compensation"] is False


async def test_state_estimation_switched_at_run_time(client):
    assert (await client.get("/api/controller")).json()["state_estimation"] is True
    r = await client.put("/api/controller", json={"state_estimation": False})
    assert r.status_code == 200 and r.json()["state_estimation"] is False
    assert r.json()["delay_compensation"] is True                     # nothing else changed
    r = await client.put("/api/controller", json={"state_estimation": 3})
    assert r.status_code == 422 and field_of(r) == [("body", "state_estimation")]


async def test_metrics_and_fleet_shapes(client):
    m = (await client.get("/api/metrics")).json()
    for key in ("ticks", "tick_hz", "tick_period_ms", "tick_jitter_ms", "solve_ms",
                "deadline_ms", "solver_failures", "late_solves", "fallbacks", "collisions",
                "safety"):
        assert key in m
    assert m["deadline_ms"] == pytest.approx(80.0)
    assert m["mavlink"]["signature_rejected"] == {"total": 0, "unsigned": 0, "bad_signature": 0}
    fleet = (await client.get("/api/fleet")).json()
    assert fleet == {"vehicles": [], "origin": None, "candidates": [], "unadmitted_frames": 0,
                     "sources": {}}


async def test_recordings_list_and_download(client):
    recs = (await client.get("/api/recordings")).json()["recordings"]
    assert len(recs) == 1 and recs[0]["name"].endswith(".tlog")
    name = recs[0]["name"]
    assert recs[0]["events"] == name.replace(".tlog", ".events.jsonl")
    r = await client.get(f"/api/recordings/{name}/events")
    assert r.status_code == 200 and b'"kind": "service"' in r.content
    assert (await client.get("/api/recordings/..%2Fsecrets.tlog")).status_code == 404
    assert (await client.get("/api/recordings/nope.tlog")).status_code == 404
    r = await client.post("/api/replay", json={"name": name, "speed": 1.0})
    assert r.status_code == 409 and "running session" in r.json()["detail"]
