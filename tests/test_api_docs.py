"""/docs and /redoc (service/api/docs.py) render offline: every asset comes from the service.

Headless Chromium loads each page with every request that does not go to the service aborted
(and recorded), as on a field laptop with no network: the page must render the API anyway.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import web_support as ws
from api_support import Live, live_fixture

from service.api.docs import ASSETS_URL

live = live_fixture()


def test_docs_pages_reference_only_local_assets(live: Live) -> None:
    for path in ("/docs", "/redoc"):
        html = httpx.get(live.base_url + path, timeout=10).text
        assert ASSETS_URL in html
        assert "cdn.jsdelivr" not in html and "fonts.googleapis" not in html, path
    for asset in ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.js", "favicon.png"):
        r = httpx.get(f"{live.base_url}{ASSETS_URL}/{asset}", timeout=10)
        assert r.status_code == 200 and len(r.content) > 1000, asset


@pytest.fixture(scope="module")
def offline_page(live: Live) -> Iterator[tuple[Any, list[str]]]:
    if not ws.CHROMIUM.exists():
        pytest.skip("Debian chromium is not installed at /usr/bin/chromium")
    blocked: list[str] = []

    def only_local(route: Any) -> None:
        if route.request.url.startswith(live.base_url):
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort("internetdisconnected")

    with ws.chromium_browser() as browser:
        context = browser.new_context(viewport={"width": 1400, "height": 900})
        context.route("**/*", only_local)
        yield context.new_page(), blocked
        context.close()


@pytest.mark.browser
def test_swagger_ui_renders_offline(live: Live, offline_page: tuple[Any, list[str]]) -> None:
    page, blocked = offline_page
    page.goto(live.base_url + "/docs")
    page.wait_for_selector(".swagger-ui .info .title", timeout=20_000)
    assert "formation-gcs" in page.inner_text(".swagger-ui .info .title")
    page.wait_for_selector(".opblock", timeout=20_000)
    assert page.locator(".opblock").count() >= 20        # every route of the API is listed
    assert page.locator(".opblock-summary-path", has_text="/api/mission").count() >= 1
    assert blocked == []


@pytest.mark.browser
def test_redoc_renders_offline(live: Live, offline_page: tuple[Any, list[str]]) -> None:
    page, blocked = offline_page
    page.goto(live.base_url + "/redoc")
    page.wait_for_selector("h1", timeout=20_000)
    assert "formation-gcs" in page.inner_text("h1")
    page.get_by_text("/api/obstacles").first.wait_for(timeout=20_000)
    assert blocked == []
