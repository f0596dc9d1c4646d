"""Bearer tokens off loopback: control endpoints and /ws refuse without the token."""


import httpx
import pytest
import websockets

from service.config import ServiceConfig
from service.testing import running_service

TOKEN = "test-token-0123456789"


def config(link: str, **kw) -> ServiceConfig:
    return ServiceConfig(links=(link,), record=False, **kw)


async def test_off_loopback_requires_the_token_for_control_and_ws(idle_link):
    # Configured for 0.0.0.0 (the auth decision); the test harness itself listens on loopback.
    async with running_service(config(idle_link, host="0.0.0.0", token=TOKEN), count=0) as svc:
        async with httpx.AsyncClient(base_url=svc.base_url, timeout=5) as c:
            assert (await c.get("/api/auth")).json() == {"required": True}
            assert (await c.get("/api/fleet")).status_code == 200        # GETs stay open
            r = await c.post("/api/mission/pause")
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
            r = await c.post("/api/obstacles", json={"kind": "cylinder", "center": [1, 2],
                                                     "radius": 1.0},
                             headers={"Authorization": "Bearer wrong-token-xxxxxxxx"})
            assert r.status_code == 401
            auth = {"Authorization": f"Bearer {TOKEN}"}
            r = await c.post("/api/obstacles", json={"kind": "cylinder", "center": [1, 2],
                                                     "radius": 1.0}, headers=auth)
            assert r.status_code == 201
            r = await c.post("/api/mission/pause", headers=auth)
            assert r.status_code == 409                 # past auth: refused for its state
        with pytest.raises(websockets.InvalidStatus):
            async with websockets.connect(svc.ws_url):
                pass
        async with websockets.connect(f"{svc.ws_url}?token={TOKEN}") as ws:
            assert '"type"' in await ws.recv()


async def test_generated_token_when_none_is_configured(idle_link):
    async with running_service(config(idle_link, host="0.0.0.0"), count=0) as svc:
        token = svc.runtime.token
        assert token and len(token) >= 24
        async with httpx.AsyncClient(base_url=svc.base_url, timeout=5) as c:
            assert (await c.put("/api/controller", json={"horizon": 15})).status_code == 401
            r = await c.put("/api/controller", json={"horizon": 15},
                            headers={"Authorization": f"Bearer {token}"})
            assert r.status_code == 200 and r.json()["horizon"] == 15


async def test_loopback_needs_no_token_and_has_no_cors(idle_link):
    async with running_service(config(idle_link), count=0) as svc:
        async with httpx.AsyncClient(base_url=svc.base_url, timeout=5) as c:
            assert (await c.get("/api/auth")).json() == {"required": False}
            r = await c.put("/api/controller", json={"horizon": 12},
                            headers={"Origin": "http://evil.example"})
            assert r.status_code == 200
            assert "access-control-allow-origin" not in r.headers
        async with websockets.connect(svc.ws_url) as ws:
            assert '"type"' in await ws.recv()


async def test_every_control_endpoint_refuses_without_the_token(idle_link):
    """Walks the service's own OpenAPI schema, so an endpoint added without the dependency
    fails here: every non-GET route under /api but /api/auth answers 401 without a token."""
    async with running_service(config(idle_link, host="0.0.0.0", token=TOKEN), count=0) as svc, \
            httpx.AsyncClient(base_url=svc.base_url, timeout=5) as c:
        paths = (await c.get("/openapi.json")).json()["paths"]
        control = [(m.upper(), p) for p, ops in paths.items() for m in ops
                   if m not in ("get", "head") and p.startswith("/api/") and p != "/api/auth"]
        # fleet, mission (PUT, commands), obstacles (POST, PUT, DELETE), controller, replay
        # (POST, PUT, seek, commands)
        assert len(control) >= 11, control
        for method, path in control:
            url = path.replace("{command}", "start").replace("{obstacle_id}", "obs-1")
            r = await c.request(method, url, json={})
            assert r.status_code == 401, (method, path, r.status_code, r.text)
            assert r.headers["www-authenticate"] == "Bearer"
