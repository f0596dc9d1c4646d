"""The map's cursor readout (web/cursor.js): fleet NED and, once the fleet origin is known,
latitude/longitude by the same conversion as mavlink_bridge/frames.py, in headless Chromium."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
import web_support as ws

from mavlink_bridge.frames import LocalTangentPlane

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not ws.CHROMIUM.exists(),
                       reason="Debian chromium is not installed at /usr/bin/chromium"),
]

ORIGIN = (47.397742, 8.545594, 488.0)       # the fake service's fleet origin
PLANE = LocalTangentPlane.from_origin(ORIGIN)


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    served = ws.start_fake(tmp_path_factory.mktemp("fake"), count=4)
    try:
        with ws.chromium_browser() as browser:
            context = browser.new_context(viewport={"width": 1400, "height": 900})
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(served.base_url + "/")
            # The first fit moves the view once the fleet's positions arrive; hovering
            # before it would read the view the pointer was first moved in.
            page.wait_for_function("window.gcs && window.gcs.cursor.plane !== null"
                                   " && window.gcs.map.fitted", timeout=20_000)
            page.errors = errors
            yield page
            context.close()
    finally:
        ws.stop(served)


def test_js_conversion_matches_the_bridge(page: Any) -> None:
    for north, east in [(0.0, 0.0), (25.0, -40.0), (-1500.0, 2300.0), (30_000.0, 45_000.0)]:
        lat, lon = page.evaluate(f"window.gcs.cursor.plane.toLatLon({north}, {east})")
        want = PLANE.to_geodetic(north, east, 0.0)
        assert (lat, lon) == pytest.approx(want[:2], abs=1e-9)      # ~0.1 mm
        n, e = page.evaluate(f"window.gcs.cursor.plane.toNorthEast({lat}, {lon})")
        assert (n, e) == pytest.approx((north, east), abs=1e-4)


def hover(page: Any, fx: float, fy: float) -> tuple[float, float]:
    """Move the pointer to a fraction of the map; return its CSS px on the map once the page
    has seen the move (Chromium delivers pointer moves with the next animation frame, after
    mouse.move has returned)."""
    box = page.locator("#map").bounding_box()
    sx, sy = fx * box["width"], fy * box["height"]
    page.mouse.move(box["x"] + sx, box["y"] + sy)
    page.wait_for_function("([x, y]) => { const p = window.gcs.map.pointer;"
                           " return p !== null && Math.hypot(p[0] - x, p[1] - y) < 1; }",
                           arg=[sx, sy], timeout=5_000)
    return sx, sy


def test_hovering_the_map_shows_lat_lon_under_the_cursor(page: Any) -> None:
    sx, sy = hover(page, 0.37, 0.61)
    text = page.inner_text("#cursor-pos")
    north, east = page.evaluate(f"window.gcs.map.view.toWorld({sx}, {sy})")
    m = re.search(r"N (-?[\d.]+)\s+E (-?[\d.]+) m\s+·\s+([\d.]+)° ([NS])\s+([\d.]+)° ([EW])", text)
    assert m, text
    assert float(m[1]) == pytest.approx(north, abs=0.06)
    assert float(m[2]) == pytest.approx(east, abs=0.06)
    lat = float(m[3]) * (1 if m[4] == "N" else -1)
    lon = float(m[5]) * (1 if m[6] == "E" else -1)
    want = PLANE.to_geodetic(north, east, 0.0)
    assert (lat, lon) == pytest.approx(want[:2], abs=2e-6)            # 6 decimals shown
    assert page.errors == []


def test_the_readout_follows_the_view_moving_under_a_still_pointer(page: Any) -> None:
    sx, sy = hover(page, 0.52, 0.33)
    before = page.text_content("#cursor-pos")
    # What follow mode or a zoom does between pointer moves: the view shifts 25 m north.
    page.evaluate("() => { window.gcs.map.view.cn += 25; window.gcs.map.dirty = true; }")
    page.wait_for_function("t => document.querySelector('#cursor-pos').textContent !== t",
                           arg=before, timeout=5_000)
    north, east = page.evaluate(f"window.gcs.map.view.toWorld({sx}, {sy})")
    m = re.search(r"N (-?[\d.]+)\s+E (-?[\d.]+) m", page.inner_text("#cursor-pos"))
    assert m
    assert float(m[1]) == pytest.approx(north, abs=0.06)
    assert float(m[2]) == pytest.approx(east, abs=0.06)
    m0 = re.search(r"N (-?[\d.]+)", before)
    assert m0 and float(m[1]) - float(m0[1]) == pytest.approx(25.0, abs=0.11)
    assert page.errors == []


def test_without_an_origin_only_ned_is_shown(page: Any) -> None:
    # A readout of its own: the page's one follows /api/fleet, which has an origin.
    texts = page.evaluate(f"""async () => {{
        const m = await import("/cursor.js");
        const r = new m.CursorReadout(document.createElement("span"));
        r.setOrigin(null); r.show(12.34, -5.6);
        const before = r.el.textContent;
        r.setOrigin({list(ORIGIN)});
        return [before, r.el.textContent];
    }}""")
    assert texts[0] == "N 12.3  E -5.6 m"
    assert texts[1].startswith("N 12.3  E -5.6 m  ·  47.3978") and "° N" in texts[1]
