"""Dashboard behaviour that the loopback service cannot show, driven in headless Chromium against
the real app over a fake service (tests/fake_station.py): the token prompt (auth required), API
errors in words, the warning banner, map editing of waypoints and obstacles, and bounded
buffers."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import web_support as ws

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not ws.CHROMIUM.exists(), reason="Debian chromium is not installed at /usr/bin/chromium"
    ),
]

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def fake(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ws.Served]:
    # spacing 0.5 m < 2 r_drone + margin = 0.8 m: the fleet is permanently "too close"
    served = ws.start_fake(tmp_path_factory.mktemp("fake"), count=4, token=TOKEN, spacing=0.5)
    yield served
    ws.stop(served)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with ws.chromium_browser() as b:
        yield b


@pytest.fixture(scope="module")
def page(browser: Any, fake: ws.Served) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1600, "height": 1000})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(fake.base_url + "/")
    page.errors = errors
    yield page
    context.close()


def api(fake: ws.Served, path: str) -> Any:
    r = httpx.get(fake.base_url + path, timeout=5)
    r.raise_for_status()
    return r.json()


def enter_token(page: Any, token: str) -> None:
    page.wait_for_selector("#token-dialog[open]", timeout=5000)
    page.fill("#token-input", token)
    page.click("#token-form button[value=ok]")


@pytest.fixture(autouse=True)
def signed_in(request: pytest.FixtureRequest, page: Any) -> None:
    """Every test but the token prompt's own starts live with the token, so that each also runs
    alone (-k): in file order the prompt's test has entered it already."""
    if request.node.name == "test_token_prompt_then_live":
        return
    if page.evaluate("sessionStorage.getItem('formation-gcs.token')") != TOKEN:
        enter_token(page, TOKEN)
    page.wait_for_function(
        "document.querySelector('#conn').dataset.state === 'live'", timeout=10000
    )


def test_token_prompt_then_live(page: Any, fake: ws.Served) -> None:
    # No token yet: the prompt opens by itself; a wrong token is refused by the WS and asked again.
    enter_token(page, "wrong")
    page.wait_for_selector("#token-dialog[open]", timeout=8000)
    assert "refused" in page.inner_text("#token-error")
    enter_token(page, TOKEN)
    page.wait_for_function(
        "document.querySelector('#conn').dataset.state === 'live'", timeout=10000
    )
    assert page.evaluate("sessionStorage.getItem('formation-gcs.token')") == TOKEN
    page.wait_for_function("window.gcs.store.vehicles.size === 4", timeout=5000)
    assert not page.errors


def test_error_messages_in_words(page: Any) -> None:
    described = page.evaluate(
        """async () => {
            const m = await import('/errors.js');
            const item = (loc, msg) => ({detail: [{loc, msg, type: 'value_error'}]});
            return [
              m.describeError(422, item(['body', 'horizon'],
                                        'Value error, must be ≥ control horizon')),
              m.describeError(422, item(['body', 'waypoints', 1, 'speed'], 'Input should be > 0')),
              m.describeError(409, {detail: 'cannot pause while idle'}),
              m.describeError(401, null),
              m.describeError(404, {detail: "no obstacle 'x'"}),
            ];
        }"""
    )
    assert described == [
        "Field 'horizon': must be ≥ control horizon",
        "Field 'waypoints[1].speed': Input should be > 0",
        "cannot pause while idle",
        "A valid access token is required (HTTP 401)",
        "Not found: no obstacle 'x'",
    ]


def test_controller_422_shown_and_valid_change_applied(page: Any, fake: ws.Served) -> None:
    page.evaluate("document.querySelector('#error-banner').hidden = true")
    map_before = page.locator("#map").bounding_box()
    page.fill("#ctrl-form input[name=control_horizon]", "30")
    page.click("#ctrl-apply")
    page.wait_for_function("document.querySelector('#ctrl-status').textContent.includes('horizon')")
    # the service's own words, naming the field (the controller settings refuse C > K)
    assert page.inner_text("#ctrl-status") == (
        "Field 'control_horizon': MPCConfig.control_horizon C = 30 must not exceed "
        "MPCConfig.horizon K = 20")
    assert "Field 'control_horizon'" in page.inner_text("#error-banner")
    # the banner has its own strip: the map does not jump under the operator's cursor
    assert page.locator("#map").bounding_box() == map_before
    assert api(fake, "/api/controller")["control_horizon"] == 10
    page.fill("#ctrl-form input[name=control_horizon]", "8")
    page.fill("#ctrl-form input[name='weights.q_pos']", "2.5")
    page.click("#ctrl-apply")
    page.wait_for_function("document.querySelector('#ctrl-status').textContent === 'applied'")
    c = api(fake, "/api/controller")
    assert (c["control_horizon"], c["weights"]["q_pos"], c["horizon"]) == (8, 2.5, 20)


def click_world(page: Any, x: float, y: float, button: str = "left") -> None:
    sx, sy = page.evaluate(f"window.gcs.map.view.toScreen({x}, {y})")
    box = page.locator("#map").bounding_box()
    page.mouse.click(box["x"] + sx, box["y"] + sy, button=button)


def drag_world(page: Any, a: tuple[float, float], b: tuple[float, float]) -> None:
    box = page.locator("#map").bounding_box()
    (ax, ay), (bx, by) = (
        page.evaluate(f"window.gcs.map.view.toScreen({x}, {y})") for x, y in (a, b)
    )
    page.mouse.move(box["x"] + ax, box["y"] + ay)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(box["x"] + ax + (bx - ax) * k / 10, box["y"] + ay + (by - ay) * k / 10)
    page.mouse.up()


def test_waypoints_edited_on_the_map(page: Any, fake: ws.Served) -> None:
    assert page.locator("#wp-apply").is_enabled()  # idle: the mission may be changed
    page.click("button.tool[data-tool=waypoints]")
    page.wait_for_selector("#waypoint-panel:not([hidden])")
    original = api(fake, "/api/mission")["mission"]["waypoints"]
    before = len(original)
    assert page.locator("#wp-list li").count() == before
    # drag the second waypoint 6 m north
    x0, y0 = original[1]["position"][:2]
    drag_world(page, (x0, y0), (x0 + 6.0, y0))
    click_world(page, 10.0, 20.0)
    click_world(page, 25.0, 35.0)
    click_world(page, 25.0, 35.0, button="right")  # right-click deletes the point under the cursor
    click_world(page, 30.0, 40.0)
    assert page.locator("#wp-list li").count() == before + 2
    # a click on the first leg inserts a waypoint there, not at the end
    (n0, e0), (n1, e1) = original[0]["position"][:2], (x0 + 6.0, y0)
    click_world(page, (n0 + n1) / 2, (e0 + e1) / 2)
    assert page.locator("#wp-list li").count() == before + 3
    page.fill("#wp-speed", "3")
    page.click("#wp-apply")
    page.wait_for_selector("#waypoint-panel[hidden]", state="attached", timeout=5000)
    wps = api(fake, "/api/mission")["mission"]["waypoints"]
    assert len(wps) == before + 3
    assert math.dist(wps[1]["position"][:2], [(n0 + n1) / 2, (e0 + e1) / 2]) < 0.5
    assert math.dist(wps[-2]["position"][:2], [10.0, 20.0]) < 0.5
    assert math.dist(wps[-1]["position"][:2], [30.0, 40.0]) < 0.5
    assert wps[-1]["speed"] == 3
    assert math.dist(wps[2]["position"][:2], [x0 + 6.0, y0]) < 0.5
    assert wps[0]["position"] == original[0]["position"]


def test_obstacle_dragged_edited_deleted(page: Any, fake: ws.Served) -> None:
    page.click("button.tool[data-tool=select]")
    page.click("#btn-fit")
    s1 = next(o for o in api(fake, "/api/obstacles")["obstacles"] if o["id"] == "s1")
    sx, sy = page.evaluate(f"window.gcs.map.view.toScreen({s1['center'][0]}, {s1['center'][1]})")
    tx, ty = page.evaluate(
        f"window.gcs.map.view.toScreen({s1['center'][0] + 5}, {s1['center'][1] - 4})"
    )
    box = page.locator("#map").bounding_box()
    page.mouse.move(box["x"] + sx, box["y"] + sy)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(box["x"] + sx + (tx - sx) * k / 10, box["y"] + sy + (ty - sy) * k / 10)
    page.mouse.up()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        moved = api(fake, "/api/obstacles/s1")
        if moved["center"] != s1["center"]:
            break
        time.sleep(0.1)
    assert math.dist(moved["center"], [s1["center"][0] + 5, s1["center"][1] - 4]) < 0.3
    # click it: the edit panel opens; give it a velocity and a new radius
    page.mouse.click(box["x"] + tx, box["y"] + ty)
    page.wait_for_selector("#obstacle-panel:not([hidden])")
    assert page.inner_text("#obs-id") == "s1"
    page.fill("#obs-vx", "0.5")
    page.fill("#obs-edit-radius", "2.5")
    page.click("#obs-apply")
    page.wait_for_function(
        "document.querySelector('#event-log').textContent.includes('obstacle s1 updated')"
    )
    edited = api(fake, "/api/obstacles/s1")
    assert edited["velocity"] == [0.5, 0.0] and edited["radius"] == 2.5
    page.click("#obs-delete")
    page.wait_for_selector("#obstacle-panel[hidden]", state="attached")
    assert "s1" not in {o["id"] for o in api(fake, "/api/obstacles")["obstacles"]}


def test_start_needs_the_token_and_warnings_show(page: Any, fake: ws.Served) -> None:
    page.wait_for_function("!document.querySelector('#mission-buttons [data-cmd=start]').disabled")
    page.click("#mission-buttons [data-cmd=start]")
    page.wait_for_function(
        "document.querySelector('#mission-state').textContent.includes('flying')", timeout=5000
    )
    assert api(fake, "/api/mission")["state"] == "flying"
    # buttons follow "allowed": flying -> pause/abort/land on, start/resume off; the
    # autopilot hold is offered while armed, disarm is not (the fleet is in the air)
    page.wait_for_function("window.gcs.controls.anyArmed", timeout=5000)
    enabled = page.evaluate(
        "[...document.querySelectorAll('#mission-buttons button')]"
        ".filter(b => !b.disabled).map(b => b.dataset.cmd)"
    )
    assert sorted(enabled) == ["abort", "hold", "land", "pause"]
    disarm = page.locator("#mission-buttons [data-cmd=disarm]")
    assert "flying" in (disarm.get_attribute("title") or "")
    # 0.5 m spacing is below the 0.8 m separation line: banner, highlighted rows
    # (the service warns from twice the line on, "getting close", while they close in)
    page.wait_for_function(
        "document.querySelector('#warning-banner').textContent.includes('closer than allowed')",
        timeout=15000)
    banner = page.inner_text("#warning-banner")
    assert "Drones closer than allowed" in banner, banner
    assert " < 0.80 m allowed" in banner, banner  # the number is below the line it names
    assert page.locator("#fleet-table tr.warn").count() >= 2
    page.wait_for_function("window.gcs.store.series.solve.length > 20", timeout=10000)
    Path(ws.SCREENSHOTS).mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ws.SCREENSHOTS / "offline-warnings.png"))
    assert not page.errors


def test_buffers_are_bounded(page: Any) -> None:
    sizes = page.evaluate(
        """async () => {
            const { Ring } = await import('/ring.js');
            const r = new Ring(100, 2);
            for (let i = 0; i < 10000; i++) r.push(i, 2 * i);
            const s = window.gcs.store;
            const trails = [...s.vehicles.values()].map(v => v.trail.data.length);
            return {len: r.length, first: r.get(0, 0), last: r.last(1), bytes: r.data.length,
                    trails, log: document.querySelectorAll('#event-log li').length};
        }"""
    )
    assert sizes["len"] == 100 and sizes["first"] == 9900 and sizes["last"] == 19998
    assert sizes["bytes"] == 200
    assert len(set(sizes["trails"])) == 1  # fixed-size storage, whatever the flight length
    assert sizes["log"] <= 300


def test_repeated_events_are_counted_not_repeated(page: Any) -> None:
    texts = page.evaluate(
        """() => {
            const log = window.gcs.log;
            log.clear();
            const e = {kind: "fallback", message: "shifted: solve missed its deadline",
                       level: "warning", vehicle: null};
            for (let i = 0; i < 5; i++) log.add(e);
            log.add({kind: "link_lost", message: "vehicle 3: link lost", level: "warning",
                     vehicle: 3});
            log.add(e);
            return [...document.querySelectorAll('#event-log li')].map(li => li.textContent);
        }"""
    )
    assert len(texts) == 3, texts
    assert texts[0].endswith("deadline ×5") and "link lost" in texts[1], texts
    assert "×" not in texts[2], texts


def test_replay_seek_and_speed(page: Any, fake: ws.Served) -> None:
    page.click("#mission-buttons [data-cmd=abort]")
    page.wait_for_function(
        "document.querySelector('#mission-state').textContent.includes('aborted')"
    )
    page.click("#rec-refresh")
    page.select_option("#rec-select", "fake-flight.tlog")
    page.click("#rp-play")
    page.wait_for_selector("#replay-badge:not([hidden])", timeout=5000)
    assert api(fake, "/api/replay")["active"]
    # the slider seeks when released (its "change" event)
    page.eval_on_selector(
        "#rp-seek", "el => { el.value = '30'; el.dispatchEvent(new Event('change')); }"
    )
    page.wait_for_function("window.gcs.store.replay && window.gcs.store.replay.position_s >= 30")
    assert 30 <= api(fake, "/api/replay")["position_s"] < 35
    page.select_option("#rp-speed", "4")
    page.wait_for_function("window.gcs.store.replay.speed === 4")
    assert api(fake, "/api/replay")["speed"] == 4
    page.click("#rp-pause")
    page.wait_for_function("document.querySelector('#rp-pause').textContent === 'Resume'")
    assert api(fake, "/api/replay")["paused"]
    page.click("#rp-stop")
    page.wait_for_selector("#replay-badge[hidden]", state="attached", timeout=5000)
    assert not api(fake, "/api/replay")["active"]


def test_avoidance_method_and_views(page: Any, fake: ws.Served) -> None:
    options = page.eval_on_selector_all(
        "#ctrl-form select[name=avoidance] option", "os => os.map(o => o.value)"
    )
    assert options == api(fake, "/api/controller")["methods"]
    page.select_option("#ctrl-form select[name=avoidance]", "log-barrier")
    page.click("#ctrl-apply")
    page.wait_for_function("document.querySelector('#ctrl-status').textContent === 'applied'")
    assert api(fake, "/api/controller")["avoidance"] == "log-barrier"
    # altitude against time, sensing rings: drawn without errors
    page.select_option("#alt-axis", "t")
    page.check("#tog-sensing")
    page.wait_for_timeout(500)
    page.screenshot(path=str(ws.SCREENSHOTS / "offline-time-axis.png"))
    assert not page.errors
