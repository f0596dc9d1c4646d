"""The dashboard in headless Chromium against the real service with stub vehicles
(`formation-gcs serve --stub 4 --scenario case2 --time-scale 3`): it loads without console
errors, shows the drones moving, Start flies the mission and the plots update, an obstacle placed
by clicking the map reaches the API (a cylinder, and a prism from clicked corners), a recording
replays, and a vehicle whose link is lost mid-flight is shown as lost while Hold stops the rest
(`web_support.start_harness`: the real service with its stubs in-process, so one can be
silenced). Screenshots go to artifacts/screenshots/."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import web_support as ws

pytestmark = [
    pytest.mark.browser,
    pytest.mark.flight,
    pytest.mark.skipif(
        not ws.CHROMIUM.exists(), reason="Debian chromium is not installed at /usr/bin/chromium"
    ),
]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("service")


@pytest.fixture(scope="module")
def service(workdir: Path) -> Iterator[ws.Served]:
    served = ws.start_service(workdir, stubs=4, scenario="case2", time_scale=3.0)
    yield served
    ws.stop(served)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with ws.chromium_browser() as b:
        yield b


@pytest.fixture(scope="module")
def page(browser: Any, service: ws.Served) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1600, "height": 1000})
    page = context.new_page()
    page.console_errors = []
    page.on("console", lambda m: m.type == "error" and page.console_errors.append(m.text))
    page.on("pageerror", lambda e: page.console_errors.append(f"uncaught: {e}"))
    page.goto(service.base_url + "/")
    yield page
    context.close()


def api(service: ws.Served, method: str, path: str, **kwargs: Any) -> Any:
    r = httpx.request(method, service.base_url + path, timeout=10, **kwargs)
    r.raise_for_status()
    return r.json()


def wait_until(what: str, check: Callable[[], Any], timeout_s: float, service: ws.Served) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(
        f"{what} not seen within {timeout_s} s; service log:\n{service.log_tail(3000)}"
    )


def shot(page: Any, name: str) -> None:
    ws.SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ws.SCREENSHOTS / f"{name}.png"))


def positions(page: Any) -> dict[int, list[float]]:
    raw = page.evaluate(
        "Object.fromEntries([...window.gcs.store.vehicles].map(([id, v]) => [id, v.position]))"
    )
    return {int(k): v for k, v in raw.items() if v}


def test_loads_without_errors_and_shows_the_fleet(page: Any, service: ws.Served) -> None:
    page.wait_for_function(
        "document.querySelector('#conn').dataset.state === 'live'", timeout=15000
    )
    page.wait_for_function("window.gcs.store.vehicles.size === 4", timeout=10000)
    page.wait_for_function(
        "document.querySelectorAll('#fleet-table tbody tr').length === 4", timeout=5000
    )
    fleet_ids = sorted(v["id"] for v in api(service, "GET", "/api/fleet")["vehicles"])
    rows = page.eval_on_selector_all(
        "#fleet-table tbody tr", "rows => rows.map(r => Number(r.dataset.id))"
    )
    assert sorted(rows) == fleet_ids
    # the map follows the frames: every drone's last drawn position is the one the WS sent
    assert sorted(positions(page)) == fleet_ids
    shot(page, "01-loaded")
    assert page.console_errors == []


def test_invalid_controller_change_is_explained(page: Any, service: ws.Served) -> None:
    before = api(service, "GET", "/api/controller")
    page.fill("#ctrl-form input[name=control_horizon]", str(before["horizon"] + 5))
    page.click("#ctrl-apply")
    page.wait_for_function(
        "document.querySelector('#ctrl-status').textContent.startsWith('Field ')", timeout=5000
    )
    status = page.inner_text("#ctrl-status")
    assert "horizon" in status, status  # names the field, in words, not a JSON dump
    assert "{" not in status and "loc" not in status
    assert api(service, "GET", "/api/controller")["control_horizon"] == before["control_horizon"]
    page.click("#ctrl-reload")
    page.wait_for_function(
        "document.querySelector('#ctrl-form input[name=control_horizon]').value"
        f" === '{before['control_horizon']}'"
    )
    # the browser logs the refused PUT on its console; that one is expected, nothing else is
    page.console_errors[:] = [e for e in page.console_errors if "status of 422" not in e]
    assert page.console_errors == []


def test_controller_kind_and_engine_shown_and_switched(page: Any, service: ws.Served) -> None:
    before = api(service, "GET", "/api/controller")
    page.click("#ctrl-reload")
    sel = "#ctrl-form select[name={}] option"
    page.wait_for_function(
        f"document.querySelectorAll('{sel.format('engine')}').length === {len(before['engines'])}",
        timeout=5000)
    assert page.eval_on_selector_all(sel.format("controller"),
                                     "os => os.map(o => o.value)") == before["controllers"]
    assert page.input_value("#ctrl-form select[name=controller]") == before["controller"]
    apply_choices(page, service, "controller", ("distributed", before["controller"]))
    assert page.console_errors == []


def apply_choices(page: Any, service: ws.Served, name: str, choices: tuple[str, ...]) -> None:
    """Choose each of ``choices`` in the controller panel's select ``name`` and apply it: the
    panel says so and the service has it. End on the value the service had, for the tests
    after."""
    for choice in choices:
        page.select_option(f"#ctrl-form select[name={name}]", choice)
        page.click("#ctrl-apply")
        page.wait_for_function(
            "document.querySelector('#ctrl-status').textContent === 'applied'", timeout=30000)
        assert api(service, "GET", "/api/controller")[name] == choice
        page.evaluate("document.querySelector('#ctrl-status').textContent = ''")


def test_the_nlp_hessian_is_shown_and_switched(page: Any, service: ws.Served) -> None:
    before = api(service, "GET", "/api/controller")["nlp_hessian"]
    page.click("#ctrl-reload")
    page.wait_for_function(
        f"document.querySelector('#ctrl-form select[name=nlp_hessian]').value === '{before}'",
        timeout=5000)
    apply_choices(page, service, "nlp_hessian", ("exact", before))
    assert page.console_errors == []


def test_start_flies_the_mission_and_plots_update(page: Any, service: ws.Served) -> None:
    start = page.locator("#mission-buttons [data-cmd=start]")
    page.wait_for_function(
        "!document.querySelector('#mission-buttons [data-cmd=start]').disabled", timeout=10000
    )
    assert page.locator("#mission-buttons [data-cmd=pause]").is_disabled()
    start.click()
    wait_until(
        "mission flying",
        lambda: api(service, "GET", "/api/mission")["state"] == "flying",
        60.0,
        service,
    )
    page.wait_for_function(
        "document.querySelector('#mission-state').textContent.includes('flying')", timeout=5000
    )
    before = positions(page)
    solves_before = page.evaluate("window.gcs.store.series.solve.length")
    plot_before = page.evaluate("document.querySelector('#plot-solve').toDataURL()")
    page.wait_for_timeout(3000)
    after = positions(page)
    moved = {i: math.dist(before[i], after[i]) for i in before if i in after}
    assert moved and min(moved.values()) > 0.5, f"drones did not move: {moved}"
    assert page.evaluate("window.gcs.store.series.solve.length") > solves_before + 10
    assert page.evaluate("document.querySelector('#plot-solve').toDataURL()") != plot_before
    # every drone's MPC plan came through (fallback ticks carry none, so: at some point)
    assert page.evaluate("window.gcs.stats.maxPlans") == 4
    # pause is offered while flying; start is not
    assert page.locator("#mission-buttons [data-cmd=pause]").is_enabled()
    assert start.is_disabled()
    shot(page, "02-flying")
    assert page.console_errors == []


def test_obstacle_added_by_clicking_the_map(page: Any, service: ws.Served) -> None:
    before = {o["id"] for o in api(service, "GET", "/api/obstacles")["obstacles"]}
    page.click("#btn-fit")
    box = page.locator("#map").bounding_box()
    # with the pointer over the map the view holds still (no automatic re-fit under it)
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_function("window.gcs.map.hover")
    assert page.inner_text("#cursor-pos").startswith("N ")
    assert page.locator("#map").bounding_box() == box  # the read-out did not re-wrap the toolbar
    # a visible spot well clear of every drone: scan the right part of the map
    ps = list(positions(page).values())
    for fx, fy in [(0.85, 0.5), (0.85, 0.25), (0.85, 0.75), (0.15, 0.5), (0.15, 0.25), (0.5, 0.15)]:
        sx, sy = fx * box["width"], fy * box["height"]
        x, y = page.evaluate(f"window.gcs.map.view.toWorld({sx}, {sy})")
        if min(math.dist([x, y], p[:2]) for p in ps) > 4.0:
            break
    page.fill("#obs-radius", "1.2")
    page.click("button.tool[data-tool=obstacle]")
    page.mouse.click(box["x"] + sx, box["y"] + sy)

    def added() -> list[dict[str, Any]]:
        # (the service may add "lost_vehicle" obstacles on its own meanwhile)
        obstacles = api(service, "GET", "/api/obstacles")["obstacles"]
        return [o for o in obstacles if o["id"] not in before and o["source"] == "api"]

    new = wait_until("the clicked obstacle in GET /api/obstacles", added, 5.0, service)
    assert len(new) == 1
    o = new[0]
    assert o["kind"] == "cylinder" and o["radius"] == pytest.approx(1.2)
    assert math.dist(o["center"], [x, y]) < 0.3
    page.wait_for_function(
        f"window.gcs.store.obstacles.some(o => o.id === {o['id']!r})", timeout=5000
    )

    # a prism: four corners and a point inside them, double-click on the last corner; the
    # service gets their convex hull (the four corners)
    page.click("button.tool[data-tool=prism]")
    for fx, fy in [(0.15, 0.2), (0.85, 0.2), (0.5, 0.85), (0.15, 0.5)]:
        px, py = fx * box["width"], fy * box["height"]
        if (
            min(
                math.dist(page.evaluate(f"window.gcs.map.view.toWorld({px}, {py})"), p[:2])
                for p in ps
            )
            > 6.0
            and math.dist((px, py), (sx, sy)) > 120
        ):
            break  # fmt: skip
    corners = [(px - 25, py - 20), (px + 25, py - 20), (px + 30, py + 25), (px - 20, py + 25)]
    for cx, cy in [*corners[:3], (px, py)]:
        page.mouse.click(box["x"] + cx, box["y"] + cy)
    assert "4 corners" in page.inner_text("#prism-hint")
    page.mouse.dblclick(box["x"] + corners[3][0], box["y"] + corners[3][1])
    expected = [page.evaluate(f"window.gcs.map.view.toWorld({a}, {b})") for a, b in corners]

    def prisms() -> list[dict[str, Any]]:
        return [o for o in added() if o["kind"] == "prism"]

    prism = wait_until("the prism in GET /api/obstacles", prisms, 5.0, service)[0]
    assert len(prism["vertices"]) == 4
    for v in expected:
        assert min(math.dist(v, w) for w in prism["vertices"]) < 0.3, (expected, prism)
    page.click("button.tool[data-tool=select]")
    shot(page, "03-obstacle")
    assert page.console_errors == []


def test_replay_plays(page: Any, service: ws.Served, workdir: Path) -> None:
    """Fly, land, restart the service on the same recording directory (a running session's own
    recording is refused), then replay the first session from the dashboard."""
    page.wait_for_function(
        "!document.querySelector('#mission-buttons [data-cmd=abort]').disabled", timeout=5000
    )
    page.click("#mission-buttons [data-cmd=abort]")
    wait_until(
        "the fleet back on the ground",
        lambda: api(service, "GET", "/api/mission")["state"] in ("aborted", "completed", "idle"),
        90.0,
        service,
    )
    flown = api(service, "GET", "/api/recordings")["recordings"]
    assert flown, "the flight left no recording"
    ws.stop(service)
    # the page notices the service went away, and says over the map that it is not live
    page.wait_for_selector("#conn.badge-bad", timeout=15000)
    page.wait_for_function("window.gcs.map.staleText.startsWith('NOT LIVE')", timeout=5000)
    # nothing can be commanded and the fleet table says its values are old
    page.wait_for_function(
        "[...document.querySelectorAll('#mission-buttons button')].every(b => b.disabled)",
        timeout=5000,
    )
    page.wait_for_selector("#fleet-table.stale", timeout=5000)
    shot(page, "04a-disconnected")
    second = ws.start_service(
        workdir / "second", stubs=4, scenario="case2", time_scale=3.0,
        record_dir=workdir / "recordings",
    )  # fmt: skip
    try:
        page.goto(second.base_url + "/")
        page.wait_for_function(
            "document.querySelector('#conn').dataset.state === 'live'", timeout=15000
        )
        page.console_errors.clear()  # the refused connections while the service was down
        name = flown[0]["name"]
        page.wait_for_function(
            f"[...document.querySelectorAll('#rec-select option')].some(o => o.value === {name!r})",
            timeout=5000,
        )
        page.select_option("#rec-select", name)
        page.select_option("#rp-speed", "4")
        page.click("#rp-play")

        def replay() -> dict[str, Any]:
            return api(second, "GET", "/api/replay")

        assert wait_until("replay active", lambda: replay().get("active"), 10.0, second)
        assert replay()["name"] == name
        page.wait_for_selector("#replay-badge:not([hidden])", timeout=5000)
        page.wait_for_function(
            "window.gcs.store.replay && window.gcs.store.replay.active", timeout=10000
        )
        p0 = page.evaluate("window.gcs.store.replay.position_s")
        page.wait_for_function(f"window.gcs.store.replay.position_s > {p0} + 0.5", timeout=10000)
        assert page.evaluate("window.gcs.store.vehicles.size") >= 1
        # the fleet cannot be commanded while a replay is shown (the service would refuse)
        page.wait_for_function(
            "document.querySelector('#mission-buttons [data-cmd=start]').disabled", timeout=5000
        )
        assert "replay" in (page.get_attribute("#mission-buttons [data-cmd=start]", "title") or "")
        shot(page, "04-replay")
        page.click("#rp-pause")
        wait_until("replay paused", lambda: replay().get("paused"), 5.0, second)
        page.click("#rp-stop")
        wait_until("replay stopped", lambda: not replay().get("active"), 10.0, second)
        assert page.console_errors == []
    finally:
        ws.stop(second)


def test_lost_vehicle_is_shown_and_hold_stops_the_rest(browser: Any, tmp_path: Path) -> None:
    """A stub goes silent mid-flight (the harness stops it in-process): its row turns red with
    LOST and a growing heartbeat age, the map draws it grey and labelled LOST, the event log says
    so, and the autopilot Hold stops the others while its failure on the lost one is reported."""
    served = ws.start_harness(tmp_path, count=4, scenario="case2", time_scale=3.0)
    try:
        context = browser.new_context(viewport={"width": 1600, "height": 1000})
        page = context.new_page()
        errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and errors.append(m.text))
        page.on("pageerror", lambda e: errors.append(f"uncaught: {e}"))
        page.goto(served.base_url + "/")
        page.wait_for_function("window.gcs.store.vehicles.size === 4", timeout=15000)
        hold = page.locator("#mission-buttons [data-cmd=hold]")
        disarm = page.locator("#mission-buttons [data-cmd=disarm]")
        assert hold.is_disabled() and disarm.is_disabled()  # nothing armed yet
        page.wait_for_function(
            "!document.querySelector('#mission-buttons [data-cmd=start]').disabled",
            timeout=10000,
        )
        page.click("#mission-buttons [data-cmd=start]")
        wait_until(
            "mission flying",
            lambda: api(served, "GET", "/api/mission")["state"] == "flying",
            60.0,
            served,
        )
        page.wait_for_function(
            "!document.querySelector('#mission-buttons [data-cmd=hold]').disabled",
            timeout=5000,
        )
        assert disarm.is_disabled()  # never offered in the air

        ws.silence_last_vehicle(served)
        row = page.locator("#fleet-table tbody tr[data-id='4']")
        page.wait_for_selector("#fleet-table tbody tr.lost[data-id='4']", timeout=15000)
        assert page.locator("#fleet-table tbody tr.lost").count() == 1
        cells = row.locator("td").all_inner_texts()
        assert "LOST" in cells[5], cells
        assert float(cells[6].split()[0]) >= 2.0, cells  # heartbeat age, in seconds
        page.wait_for_function("window.gcs.store.vehicles.get(4)?.lost === true", timeout=5000)
        page.wait_for_function(
            "[...document.querySelectorAll('#event-log li')]"
            ".some(li => li.textContent.includes('link lost'))",
            timeout=5000,
        )
        # drawn grey: the pixel at its centre on the map is the lost colour
        page.evaluate("window.gcs.map.fit()")
        page.wait_for_timeout(300)
        rgb = page.evaluate(
            """() => {
                const m = window.gcs.map;
                const p = window.gcs.store.vehicles.get(4).position;
                const [sx, sy] = m.view.toScreen(p[0], p[1]);
                const d = m.dpr;
                return [...m.ctx.getImageData(Math.round(sx * d), Math.round(sy * d), 1, 1).data];
            }"""
        )
        assert rgb[:3] == [0x44, 0x4C, 0x57], rgb
        shot(page, "05-lost-vehicle")

        hold.click()
        # the three live vehicles go to the autopilot's hold; vehicle 4 cannot answer
        wait_until(
            "the live vehicles holding",
            lambda: all(
                v["mode"] in ("AUTO.LOITER", "LOITER")
                for v in api(served, "GET", "/api/fleet")["vehicles"]
                if not v["link"]["lost"]
            ),
            15.0,
            served,
        )
        page.wait_for_selector("#error-banner:not([hidden])", timeout=10000)
        banner = page.inner_text("#error-text")
        assert "vehicle 4" in banner, banner
        # the operator took the fleet over: the mission let go of it and says so
        mission = api(served, "GET", "/api/mission")
        assert mission["state"] == "aborted", mission
        assert "operator sent hold" in mission["message"], mission
        shot(page, "06-hold-after-loss")
        assert errors == []
        context.close()
    finally:
        ws.stop(served)
