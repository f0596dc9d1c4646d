"""/docs (Swagger UI) and /redoc served from an installed package, never from a CDN.

FastAPI's default pages load their scripts and styles from a CDN (and ReDoc its fonts from
Google), so they are blank offline, which is where a ground station often runs. The assets come
from the ``fastapi-offline`` package's static folder instead, mounted under /docs-assets.
"""

from __future__ import annotations

import functools
from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

ASSETS_URL = "/docs-assets"
# ReDoc's bundle hard-codes one image from its CDN (the "powered by" logo): served with the
# package's favicon in its place, the page makes no request off the service at all.
REDOC_LOGO = b"https://cdn.redoc.ly/redoc/logo-mini.svg"


def assets_dir() -> Path:
    import fastapi_offline

    return Path(fastapi_offline.__file__).parent / "static"


@functools.cache
def redoc_js() -> bytes:
    data = (assets_dir() / "redoc.standalone.js").read_bytes()
    return data.replace(REDOC_LOGO, f"{ASSETS_URL}/favicon.png".encode())


def install(app: FastAPI) -> None:
    """Add /docs and /redoc; the app must be created with ``docs_url=None, redoc_url=None``."""
    @app.get(f"{ASSETS_URL}/redoc.js", include_in_schema=False)
    async def redoc_script() -> Response:
        return Response(redoc_js(), media_type="text/javascript",
                        headers={"cache-control": "public, max-age=86400"})

    app.mount(ASSETS_URL, StaticFiles(directory=assets_dir()), name="docs-assets")
    title = f"{app.title} API"
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def swagger() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=openapi_url, title=title,
                                   swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
                                   swagger_favicon_url=f"{ASSETS_URL}/favicon.png",
                                   # no badge from validator.swagger.io when served off loopback
                                   swagger_ui_parameters={"validatorUrl": None})

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=openapi_url, title=title,
                              redoc_js_url=f"{ASSETS_URL}/redoc.js",
                              redoc_favicon_url=f"{ASSETS_URL}/favicon.png",
                              with_google_fonts=False)
