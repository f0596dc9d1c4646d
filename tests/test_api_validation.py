"""Validation at the edge (service/api/models.py, errors.py, limits.py; service/bounds.py).

Every observation of issue 8 item 2 is a case here, and property tests send raw JSON text
(NaN, Infinity, 1e308, 1e400, deep nesting, huge arrays, megabyte strings) to every route of the
real service: no answer is ever >= 500, every answer is strict JSON of bounded size, and nothing
invalid is stored (the control loop keeps ticking, every GET stays strict JSON).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from api_support import Live, http_fixture, live_fixture
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import bounds as B

NASTY = ["NaN", "Infinity", "-Infinity", "1e308", "-1e308", "1e400", "-1e400", "1e-400", "0",
         "-0.0", "1e999999", "9" * 400, '""', '"x"', "null", "true", "[]", "{}",
         '"' + "A" * 5000 + '"', "[1e308, 0]", "[NaN, NaN, NaN]", "[Infinity, 0]"]


def _strict(text: str) -> Any:
    def refuse(token: str) -> Any:
        raise ValueError(f"non-strict JSON token {token}")
    return json.loads(text, parse_constant=refuse)


live = live_fixture()
http = http_fixture(30)


def send(http: httpx.Client, method: str, path: str, text: str | bytes) -> httpx.Response:
    content = text.encode() if isinstance(text, str) else text
    return http.request(method, path, content=content,
                        headers={"content-type": "application/json"})


def check(r: httpx.Response) -> Any:
    """What every answer must be: below 500, strict JSON (or empty), and small when an error."""
    assert r.status_code < 500, (r.status_code, r.text[:500])
    if r.status_code >= 400:
        assert len(r.content) < 8192, (r.status_code, len(r.content))
    if r.content and r.headers.get("content-type", "").startswith("application/json"):
        return _strict(r.text)
    return None


def locs(r: httpx.Response) -> list[tuple[Any, ...]]:
    return [tuple(e["loc"]) for e in r.json()["detail"]]


def loop_alive(live: Live) -> bool:
    """The control loop's run() is ticking (not ended, nor waiting for its supervisor's restart)."""
    return bool(live.runtime.loop.running)


# ---- the observations of issue 8, one by one ---------------------------------------------------

MISSION = {"type": "waypoints", "altitude_m": 5, "waypoints": [
    {"position": [0, 0, -5], "speed": 1}, {"position": [9, 0, -5], "speed": 2}]}
CYLINDER = {"kind": "cylinder", "center": [700, 700], "radius": 1, "velocity": [0, 0]}

NON_FINITE_CASES = [
    ("PUT", "/api/mission", '{"type": "case2", "altitude_m": NaN}', ("body", "altitude_m")),
    ("PUT", "/api/mission", '{"type": "waypoints", "altitude_m": 5, "waypoints": ['
     '{"position": [0, 0, -5], "speed": NaN}, {"position": [9, 0, -5], "speed": 2}]}',
     ("body", "waypoints", 0, "speed")),
    ("PUT", "/api/controller", '{"weights": {"q_pos": NaN}}', ("body", "weights", "q_pos")),
    ("PUT", "/api/controller", '{"avoidance_params": {"margin": Infinity}}',
     ("body", "avoidance_params", "margin")),
    ("PUT", "/api/controller", '{"horizon": NaN}', ("body", "horizon")),
    ("PUT", "/api/controller", '{"horizon": 1e400}', ("body", "horizon")),
    ("PUT", "/api/controller", '{"limits": {"a_max": -Infinity}}', ("body", "limits", "a_max")),
    ("POST", "/api/obstacles", '{"kind": "cylinder", "center": [1, 2], "radius": NaN}',
     ("body", "radius")),
    ("POST", "/api/fleet/takeoff", '{"altitude_m": Infinity}', ("body", "altitude_m")),
    ("POST", "/api/replay", '{"name": "x.tlog", "speed": NaN}', ("body", "speed")),
    ("PUT", "/api/replay", '{"speed": Infinity}', ("body", "speed")),
    ("POST", "/api/replay/seek", '{"position_s": NaN}', ("body", "position_s")),
]


@pytest.mark.parametrize(("method", "path", "text", "loc"), NON_FINITE_CASES)
def test_non_finite_numbers_are_422_naming_the_field(http, method, path, text, loc):
    r = send(http, method, path, text)
    assert r.status_code == 422, r.text
    body = check(r)
    assert loc in locs(r)
    # The echo of a non-finite input is a string, never a bare NaN token.
    echoed = [e.get("input") for e in body["detail"] if tuple(e["loc"]) == loc]
    assert all(not isinstance(v, float) or math.isfinite(v) for v in echoed)


def test_infinite_trust_region_is_refused_and_not_applied(http):
    before = http.get("/api/controller").json()
    r = send(http, "PUT", "/api/controller", '{"avoidance_params": {"trust_region": Infinity}}')
    assert r.status_code == 422 and ("body", "avoidance_params", "trust_region") in locs(r)
    # A valid field next to an invalid one is not applied either: nothing changes.
    r = send(http, "PUT", "/api/controller",
             '{"horizon": 12, "avoidance_params": {"trust_region": 1e308}}')
    assert r.status_code == 422
    assert http.get("/api/controller").json() == before


@pytest.mark.parametrize(("method", "path", "body"), [
    ("PUT", "/api/controller", {"limits": {"a_max": 1e308}}),
    ("POST", "/api/obstacles", {**CYLINDER, "radius": 1e308}),
    ("POST", "/api/obstacles", {**CYLINDER, "velocity": [1e308, 0]}),
    ("POST", "/api/obstacles", {**CYLINDER, "velocity": [80, 80]}),       # 113 m/s
    ("POST", "/api/obstacles", {**CYLINDER, "center": [1e6, 0]}),
    ("PUT", "/api/mission", {**MISSION, "altitude_m": 1e308}),
    ("PUT", "/api/mission", {**MISSION, "waypoints": [{"position": [0, 0, -5], "speed": 1},
                                                      {"position": [1e9, 0, -5], "speed": 1}]}),
])
def test_out_of_physical_bounds_is_422(http, live, method, path, body):
    obstacles = len(http.get("/api/obstacles").json()["obstacles"])
    controller = http.get("/api/controller").json()
    r = http.request(method, path, json=body)
    assert r.status_code == 422, r.text
    check(r)
    assert len(http.get("/api/obstacles").json()["obstacles"]) == obstacles
    assert http.get("/api/controller").json() == controller


def test_obstacle_at_the_speed_bound_is_stored_and_the_loop_keeps_ticking(http, live):
    ticks = http.get("/api/metrics").json()["ticks"]
    r = http.post("/api/obstacles", json={**CYLINDER, "velocity": [B.OBSTACLE_SPEED_MAX_MPS, 0]})
    assert r.status_code == 201
    made = r.json()["id"]
    try:
        deadline = ticks + 5
        for _ in range(200):
            if http.get("/api/metrics").json()["ticks"] >= deadline:
                break
            threading.Event().wait(0.05)
        assert http.get("/api/metrics").json()["ticks"] >= deadline and loop_alive(live)
        check(http.get(f"/api/obstacles/{made}"))
    finally:
        http.delete(f"/api/obstacles/{made}")


def test_a_long_recording_name_is_422_not_500(http):
    name = "r" * 300 + ".tlog"
    r = http.post("/api/replay", json={"name": name})
    assert r.status_code == 422 and ("body", "name") in locs(r)
    for path in (f"/api/recordings/{name}", f"/api/recordings/{name}/events"):
        r = http.get(path)
        assert r.status_code == 422 and ("path", "name") in locs(r)
    assert http.get("/api/recordings/" + "r" * 150 + ".tlog").status_code == 404


def test_bodies_over_the_cap_are_413_with_and_without_content_length(http):
    big = b'{"type": "waypoints", "altitude_m": 5, "pad": "' + b"x" * B.BODY_MAX_BYTES + b'"}'
    r = http.put("/api/mission", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "larger than" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:
        for _ in range(B.BODY_MAX_BYTES // 65536 + 2):
            yield b" " * 65536

    r = http.put("/api/mission", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_errors_never_echo_megabytes(http):
    r = http.put("/api/mission", json={"type": "t" * 200_000, "altitude_m": 5})
    assert r.status_code == 422 and len(r.content) < 2000
    # 5,000 bad waypoints: the count is refused, the error list stays short.
    wps = [{"position": [0, 0, "x"], "speed": -1}] * 5_000
    r = http.put("/api/mission", json={"type": "waypoints", "altitude_m": 5, "waypoints": wps})
    assert r.status_code == 422 and len(r.content) < 8192


def test_huge_integers_are_422_and_not_echoed(http):
    # 10**400 is a valid JSON integer beyond any float: echoing it must not raise (float()
    # overflows) nor send 400 digits back.
    r = http.request("POST", "/api/obstacles", content='{"kind": "cylinder", "center": [0, 0], '
                     '"radius": 1' + "0" * 400 + '}', headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert len(r.content) < 2000 and "digits" in r.text


def test_counts_are_capped(http):
    wp = {"position": [0, 0, -5], "speed": 1}
    r = http.put("/api/mission", json={**MISSION, "waypoints": [wp] * (B.WAYPOINTS_MAX + 1)})
    assert r.status_code == 422 and ("body", "waypoints") in locs(r)
    ring = [[10 * math.cos(a / 500), 10 * math.sin(a / 500)] for a in range(B.VERTICES_MAX + 1)]
    r = http.post("/api/obstacles", json={"kind": "prism", "vertices": ring})
    assert r.status_code == 422 and ("body", "vertices") in locs(r)


def test_deep_nesting_and_unreadable_bodies_are_client_errors(http):
    for text in ("[" * 100_000 + "]" * 100_000, '{"a":' * 20_000 + "1" + "}" * 20_000,
                 b"\xff\xfe{", b'{"altitude_m": 1' + b"0" * 5000 + b"}", b"\x00"):
        for path in ("/api/mission", "/api/controller"):
            r = send(http, "PUT", path, text)
            check(r)
            assert 400 <= r.status_code < 500


# ---- property tests: any JSON text to any route -----------------------------------------------

def _routes(http: httpx.Client) -> list[tuple[str, str, list[str]]]:
    """(method, path template, enum values of its path parameter) for every route in OpenAPI."""
    spec = http.get("/openapi.json").json()
    out = []
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            enums: list[str] = []
            for p in op.get("parameters", []):
                if p.get("in") == "path":
                    enums = p.get("schema", {}).get("enum", [])
            out.append((method.upper(), path, enums))
    return out


leaf = st.sampled_from(NASTY) | st.integers().map(str) | st.floats().map(
    lambda f: json.dumps(f)) | st.text(max_size=20).map(json.dumps)


def _compose(children: st.SearchStrategy[str]) -> st.SearchStrategy[str]:
    keys = st.sampled_from(["type", "altitude_m", "waypoints", "position", "speed", "kind",
                            "center", "radius", "velocity", "vertices", "weights", "limits",
                            "avoidance_params", "horizon", "a_max", "trust_region", "name",
                            "position_s", "ids", "plan", "mission", "items", "lat", "lon",
                            "alt", "center_geo", "formation", "offsets"]) | st.text(max_size=8)
    return (st.lists(children, max_size=5).map(lambda xs: "[" + ", ".join(xs) + "]")
            | st.dictionaries(keys, children, max_size=5).map(
                lambda d: "{" + ", ".join(f"{json.dumps(k)}: {v}" for k, v in d.items()) + "}"))


json_text = st.recursive(leaf, _compose, max_leaves=30)

VALID = {
    "/api/mission": MISSION,
    "/api/obstacles": CYLINDER,
    "/api/controller": {"horizon": 20, "weights": {"q_pos": 1.0}, "limits": {"a_max": 3.0},
                        "avoidance_params": {"margin": 0.2}},
    "/api/fleet": {"ids": [1], "altitude_m": 5},
    "/api/replay": {"name": "x.tlog", "speed": 1.0, "position_s": 1.0},
}


def _leaf_paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(value, dict):
        return [prefix] + [p for k, v in value.items() for p in _leaf_paths(v, (*prefix, k))]
    if isinstance(value, list):
        return [prefix] + [p for i, v in enumerate(value) for p in _leaf_paths(v, (*prefix, i))]
    return [prefix]


def _render(value: Any, path: tuple[Any, ...], token: str) -> str:
    """``value`` as JSON text with the element at ``path`` replaced by the raw ``token``."""
    if not path:
        return token
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)}: " + (_render(v, rest, token) if k == head
                                                        else json.dumps(v))
                               for k, v in value.items()) + "}"
    return "[" + ", ".join(_render(v, rest, token) if i == head else json.dumps(v)
                           for i, v in enumerate(value)) + "]"


def _valid_for(path: str) -> Any:
    for prefix, body in VALID.items():
        if path.startswith(prefix):
            return body
    return {}


@st.composite
def request_case(draw: st.DrawFn, routes: list[tuple[str, str, list[str]]]) -> tuple[str, str,
                                                                                       str]:
    method, template, enums = draw(st.sampled_from(routes))
    if "{" in template:
        value = draw(st.sampled_from(enums) if enums else st.sampled_from(
            ["obs-1", "pillar-a", "x" * 300, "%00", "..", "a%2Fb", "nosuch.tlog"]))
        path = template[:template.index("{")] + value + template[template.index("}") + 1:]
    else:
        path = template
    valid = _valid_for(path)
    how = draw(st.sampled_from(["mutate", "mutate", "random", "empty"]))
    if how == "mutate":
        where = draw(st.sampled_from(_leaf_paths(valid)))
        text = _render(valid, where, draw(json_text))
    elif how == "random":
        text = draw(json_text)
    else:
        text = draw(st.sampled_from(["", " ", "{", "nul", "\x00", "[]"]))
    return method, path, text


@pytest.fixture(scope="module")
def routes(http: httpx.Client) -> list[tuple[str, str, list[str]]]:
    found = _routes(http)
    # Every route of the API is in the schema, so every one is fuzzed.
    assert {p for _, p, _ in found} >= {"/api/mission", "/api/obstacles", "/api/controller",
                                        "/api/replay", "/api/replay/seek", "/api/fleet/{command}",
                                        "/api/recordings/{name}", "/api/obstacles/{obstacle_id}"}
    return found


def test_any_json_text_to_any_route_is_never_a_server_error(http, live, routes):
    @settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
    @given(request_case(routes))
    def run(case: tuple[str, str, str]) -> None:
        method, path, text = case
        check(send(http, method, path, text))

    run()
    assert loop_alive(live)
    for path in ("/api/obstacles", "/api/controller", "/api/mission", "/api/fleet",
                 "/api/metrics", "/api/replay"):
        r = http.get(path)
        assert r.status_code == 200 and _strict(r.text) is not None


huge_array = st.tuples(st.sampled_from(["1e308", "NaN", '{"position": [0, 0, -5], "speed": 1}',
                                        "[0, 0]", "[]"]),
                       st.integers(1_000, 60_000)).map(lambda t: "[" + ", ".join([t[0]] * t[1])
                                                        + "]")


def test_huge_arrays_anywhere_are_never_a_server_error(http, live, routes):
    keyed = [r for r in routes if r[0] in ("PUT", "POST")]

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    @given(request_case(keyed), huge_array)
    def run(case: tuple[str, str, str], array: str) -> None:
        method, path, _ = case
        valid = _valid_for(path)
        for where in _leaf_paths(valid)[:3]:
            check(send(http, method, path, _render(valid, where, array)))

    run()
    assert loop_alive(live)


# ---- schemathesis: cases generated from the OpenAPI schema, valid and invalid -----------------

def test_schemathesis_cases_from_the_schema_are_never_a_server_error(http, live):
    import schemathesis
    from hypothesis import Phase
    from schemathesis.generation import GenerationMode

    schema = schemathesis.openapi.from_url(live.base_url + "/openapi.json")
    schema.config.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
    checked = 0
    for result in schema.get_all_operations():
        operation = result.ok()

        @settings(max_examples=15, deadline=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck), database=None)
        @given(operation.as_strategy())
        def run(case: Any) -> None:
            response = case.call(base_url=live.base_url, timeout=30)
            assert response.status_code < 500, (case.method, case.formatted_path,
                                                response.status_code, response.text[:300])

        run()
        checked += 1
    assert checked >= 20
    assert loop_alive(live)
