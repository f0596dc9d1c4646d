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
            page.wait_for_function("window.gcs && window.gcs.cursor.plane !== null",
                                   timeout=20_000)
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


def test_hovering_the_map_shows_lat_lon_under_the_cursor(page: Any) -> None:
    box = page.locator("#map").bounding_box()
    sx, sy = 0.37 * box["width"], 0.61 * box["height"]
    page.mouse.move(box["x"] + sx, box["y"] + sy)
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
