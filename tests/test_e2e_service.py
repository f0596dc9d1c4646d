"""End to end: the service flies stub vehicles over real UDP MAVLink, driven through REST/WS.

Runs sped up (``time_scale``): the stubs and the control loop run X times faster than real
time while the MPC step stays 0.1 s of simulated time.
"""

import asyncio
import contextlib
import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets

from service.config import ServiceConfig
from service.testing import running_service

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(240)]

TIME_SCALE = 1.0
FORMATION_ERROR_BOUND_M = 1.0     # mean distance to the formation slots once holding at the goal
FRAME_WINDOW_TICKS = 20           # consecutive WS state frames checked for one per tick
REPLAY_TOLERANCE_M = 0.5          # 90th percentile of replayed vs recorded position


async def wait_fleet(c: httpx.AsyncClient, n: int, timeout_s: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        fleet = (await c.get("/api/fleet")).json()
        vs = fleet["vehicles"]
        if len(vs) >= n and all(v["position"] is not None for v in vs):
            return fleet
        await asyncio.sleep(0.1)
    raise AssertionError(f"fleet of {n} not ready: {fleet}")


NO_PROGRESS_S = 45.0              # simulated s without a state or progress change: stuck


async def fly_until(c: httpx.AsyncClient, states: set[str], timeout_s: float,
                    sim_now, samples: list | None = None, on_sample=None) -> dict:
    """Poll the mission until it is in ``states``. ``timeout_s`` and the stuck check are in
    the stub fleet's simulated seconds (``sim_now``): a loaded machine slows the flight and its
    clock alike, so only a flight that stops moving fails here; the test timeout bounds the
    wall time."""
    deadline = sim_now() + timeout_s
    seen, seen_at = None, sim_now()
    while sim_now() < deadline:
        m = (await c.get("/api/mission")).json()
        # The join's stages show in the message while progress stays 0.
        if (m["state"], m["progress"], m["message"]) != seen:
            seen, seen_at = (m["state"], m["progress"], m["message"]), sim_now()
        # A mission that stopped moving fails here with its state, not at the suite timeout.
        assert sim_now() - seen_at < NO_PROGRESS_S, f"no progress for {NO_PROGRESS_S} s: {m}"
        if samples is not None:
            fleet = (await c.get("/api/fleet")).json()
            samples.append((time.time(), {v["id"]: v["position"] for v in fleet["vehicles"]}))
        if on_sample is not None:
            await on_sample(m)
        if m["state"] in states:
            return m
        assert m["state"] not in {"aborted"}, m
        await asyncio.sleep(0.1)
    raise AssertionError(f"mission did not reach {states}: {m}")


class FrameWatcher:
    """Reads /ws in the background: worst separation seen, events, frame times."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.frames: list[tuple[float, dict]] = []
        self.events: list[dict] = []
        self.min_separation = np.inf
        self.task: asyncio.Task | None = None

    async def _run(self) -> None:
        async with websockets.connect(self.url, max_size=None) as ws:
            async for raw in ws:
                msg = json.loads(raw)
                if msg["type"] == "event":
                    self.events.append(msg)
                    continue
                self.frames.append((time.monotonic(), msg))
                sep = msg["metrics"]["min_separation_m"]
                if sep is not None:
                    self.min_separation = min(self.min_separation, sep)

    async def __aenter__(self):
        self.task = asyncio.create_task(self._run())
        return self

    async def __aexit__(self, *exc):
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, websockets.ConnectionClosed):
            await self.task


def interpolate(samples, t):
    """Recorded fleet positions at unix time ``t`` (linear between /api/fleet samples)."""
    times = np.array([s[0] for s in samples])
    i = int(np.searchsorted(times, t))
    if i <= 0 or i >= len(samples):
        return None
    (t0, a), (t1, b) = samples[i - 1], samples[i]
    w = (t - t0) / (t1 - t0)
    out = {}
    for k in a:
        if a[k] is not None and b.get(k) is not None:
            out[k] = (1 - w) * np.array(a[k]) + w * np.array(b[k])
    return out


async def test_case2_flown_to_completion_then_replayed(tmp_path: Path):
    cfg = ServiceConfig(scenario="case2", time_scale=TIME_SCALE, record_dir=tmp_path)
    samples: list = []
    async with running_service(cfg, count=4) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c, FrameWatcher(svc.ws_url) as ws:
        await wait_fleet(c, 4)
        r = await c.put("/api/mission", json={"type": "case2", "altitude_m": 10})
        assert r.status_code == 200, r.text
        # The scenario's own controller settings (K = 20, C = 10, margin 0.2 m), untuned.
        ctl = (await c.get("/api/controller")).json()
        assert (ctl["horizon"], ctl["control_horizon"]) == (20, 10)
        assert ctl["avoidance_params"]["margin"] == 0.2
        r = await c.post("/api/mission/start")
        assert r.status_code == 200 and r.json()["state"] == "preparing"
        await fly_until(c, {"flying"}, 40, lambda: svc.fleet.time)

        # WebSocket: one state frame per control tick, none dropped. Counted in ticks, not per
        # wall second: on a loaded machine the simulated clock (and so the loop) slows down, and
        # a rate per wall second failed there (4.5 frames/s) though no frame was missing.
        n0 = len(ws.frames)
        await svc.fleet.wait_until(lambda: len(ws.frames) >= n0 + FRAME_WINDOW_TICKS, 30.0)
        ticks = [f["tick"] for _, f in ws.frames[n0:n0 + FRAME_WINDOW_TICKS]]
        assert ticks == list(range(ticks[0], ticks[0] + FRAME_WINDOW_TICKS)), ticks

        final = await fly_until(c, {"holding"}, 90, lambda: svc.fleet.time, samples)
        assert final["progress"] == 1.0
        metrics = (await c.get("/api/metrics")).json()
        tlog = svc.runtime.paths.tlog
        for _ in range(50):                  # the next frame after the state change
            if ws.frames[-1][1]["mission"]["state"] == "holding":
                break
            await asyncio.sleep(0.05)
    assert metrics["collisions"] == 0, [e for e in ws.events if e["kind"] == "collision"]
    assert metrics["worst_clearance_m"] >= metrics["safety"]["clearance_m"], metrics
    assert metrics["formation_error_m"] < FORMATION_ERROR_BOUND_M, metrics
    assert ws.min_separation >= metrics["safety"]["separation_m"], ws.min_separation
    frame = ws.frames[-1][1]
    assert frame["mission"]["state"] == "holding" and len(frame["vehicles"]) == 4
    assert {o["id"] for o in frame["obstacles"]} >= {"pillar-a", "block", "crosser"}
    kinds = {e["kind"] for e in ws.events}
    assert "mission_state" in kinds
    events_log = tlog.with_name(tlog.name.replace(".tlog", ".events.jsonl"))
    assert events_log.stat().st_size > 0 and tlog.stat().st_size > 0

    # Replay the .tlog through the bridge: positions match what /api/fleet showed in flight.
    await check_replay(tlog, samples, tmp_path)


async def check_replay(tlog: Path, samples: list, tmp_path: Path) -> None:
    """``formation-gcs replay --shadow``: same ingest path, controller recomputed, nothing sent."""
    from service.replay import ReplayController, replay_url
    from service.runtime import Runtime

    speed = 4.0
    cfg = ServiceConfig(record=False, record_dir=tmp_path / "replay")
    rt = Runtime(cfg, links=(replay_url(tlog, speed),), shadow=True, record=False)
    errors = []
    shadow_plans = 0
    sent: list = []
    await rt.start()
    rt.bridge.send_acceleration = lambda *a: sent.append(a)
    rt.bridge.send_position_hold = lambda *a: sent.append(a)
    try:
        ctl = ReplayController(tlog, speed, True, rt.bridge, owns_bridge=False)
        await ctl.prepare()
        rt.playback.attach(ctl)
        start = time.monotonic()
        moved_at, last_pos = start, -1.0
        # The recording is as long as the flight took: on a loaded machine longer than alone.
        budget_s = 20.0 + 3.0 * rt.bridge.replay.duration_s / speed
        while time.monotonic() - start < budget_s:
            await asyncio.sleep(0.05)
            player = rt.bridge.replay
            if player.position_s != last_pos:
                moved_at, last_pos = time.monotonic(), player.position_s
            assert player.finished.is_set() or time.monotonic() - moved_at < 10.0, (
                f"replay stuck at {player.position_s} of {player.duration_s} s")
            t_rec = ctl.t0_unix + player.position_s
            recorded = interpolate(samples, t_rec)
            if recorded:
                for sysid, st in rt.bridge.snapshot().items():
                    if st.position is not None and sysid in recorded:
                        errors.append(np.linalg.norm(np.array(st.position) - recorded[sysid]))
            frame = rt.last_frame
            if frame is not None and frame["plans"] and frame["replay"]["active"]:
                shadow_plans += 1
            if player.finished.is_set():
                break
        assert player.finished.is_set()
    finally:
        await rt.stop()
    assert len(errors) > 100
    # Replay time is read a little after the frames that produced the state (scheduling), so
    # compare robustly: 90 % of samples within the tolerance.
    assert np.percentile(errors, 90) < REPLAY_TOLERANCE_M, np.percentile(errors, [50, 90, 99])
    assert shadow_plans > 20          # the shadow controller planned during the replay ...
    assert sent == []                 # ... and nothing was ever sent


async def test_replay_inside_a_running_service(tmp_path: Path):
    """POST /api/replay on a recording made by a short session of this service."""
    cfg = ServiceConfig(time_scale=2.0, record_dir=tmp_path)
    async with running_service(cfg, count=2) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        await wait_fleet(c, 2)
        await asyncio.sleep(1.0)
        name = svc.runtime.paths.tlog.name
    async with running_service(cfg, count=1) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c, FrameWatcher(svc.ws_url) as ws:
        r = await c.post("/api/replay", json={"name": name, "speed": 2.0, "shadow": False})
        assert r.status_code == 200, r.text
        assert r.json()["active"] and r.json()["name"] == name
        r = await c.post("/api/replay", json={"name": name, "speed": 2.0})
        assert r.status_code == 409                          # one at a time
        assert (await c.post("/api/mission/start")).status_code == 409
        await asyncio.sleep(0.5)
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        assert {v["id"] for v in fleet} == {1, 2}            # the recorded vehicles
        assert (await c.post("/api/replay/pause")).json()["paused"] is True
        r = await c.post("/api/replay/seek", json={"position_s": 0.2})
        assert r.status_code == 200 and r.json()["position_s"] == pytest.approx(0.2, abs=0.05)
        assert (await c.put("/api/replay", json={"speed": 3.0})).json()["speed"] == 3.0
        assert (await c.post("/api/replay/resume")).json()["paused"] is False
        assert any(f["replay"] and f["replay"]["active"] for _, f in ws.frames)
        r = await c.post("/api/replay/stop")
        assert r.status_code == 200 and r.json() == {"active": False, "name": None,
                                                     "speed": None, "position_s": None,
                                                     "duration_s": None, "paused": False,
                                                     "shadow": False}
        assert any(e["kind"] == "replay" for e in ws.events)
