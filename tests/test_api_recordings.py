"""/api/recordings and /api/replay hygiene (issues 8 and 11): what cannot be replayed is refused
with a 422 saying why, a replay ends at the end of its file, downloads of a growing recording are
consistent snapshots, listing does not read recordings through, a failed start leaves no files."""

import asyncio
import os
import socket
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import httpx
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import TlogWriter, read_tlog
from mavlink_bridge.tlog import TlogReport
from service.config import ServiceConfig, ServiceConfigError
from service.recording import iter_file, list_recordings, snapshot_size
from service.testing import running_service

ORIGIN = (47.397742, 8.545594, 488.0)


def write_flight(path: Path, seconds: float, hz: float = 20.0, t0: float = 1.7e9) -> int:
    """A recording of vehicle 1 (PX4, heartbeat 1 Hz, positions at ``hz``) ``seconds`` long."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    n = int(seconds * hz) + 1
    with TlogWriter(path) as w:
        for k in range(n):
            t = t0 + k / hz
            if k % int(hz) == 0:
                hb = mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3)
                w.write(bytes(hb.pack(mav)), t)
                mav.seq = (mav.seq + 1) & 0xFF
            pos = mavlink.MAVLink_global_position_int_message(
                int(k * 1000 / hz), int(ORIGIN[0] * 1e7) + k, int(ORIGIN[1] * 1e7),
                int((ORIGIN[2] + 5) * 1000), 5000, 10, 0, 0, 0)
            w.write(bytes(pos.pack(mav)), t)
            mav.seq = (mav.seq + 1) & 0xFF
    return n


@pytest.fixture
async def svc(tmp_path, idle_link):
    cfg = ServiceConfig(links=(idle_link,), record_dir=tmp_path)
    async with running_service(cfg, count=0) as s:
        yield s


async def test_empty_text_and_random_files_are_refused_with_why(svc, tmp_path: Path):
    (tmp_path / "empty.tlog").write_bytes(b"")
    (tmp_path / "notes.tlog").write_text("this is not a telemetry log\n" * 20)
    (tmp_path / "noise.tlog").write_bytes(os.urandom(5000))
    async with httpx.AsyncClient(base_url=svc.base_url, timeout=10) as c:
        for name, why in (("empty.tlog", "empty"), ("notes.tlog", "not a .tlog"),
                          ("noise.tlog", "not a .tlog")):
            r = await c.post("/api/replay", json={"name": name, "speed": 1.0})
            assert r.status_code == 422, (name, r.text)
            detail = r.json()["detail"][0]
            assert detail["loc"] == ["body", "name"] and why in detail["msg"], detail
            assert (await c.get("/api/replay")).json()["active"] is False


async def test_replay_ends_by_itself_without_lost_vehicles_or_failed_commands(svc,
                                                                              tmp_path: Path):
    write_flight(tmp_path / "short.tlog", 2.0)
    async with httpx.AsyncClient(base_url=svc.base_url, timeout=10) as c:
        r = await c.post("/api/replay", json={"name": "short.tlog", "speed": 4.0})
        assert r.status_code == 200, r.text
        m = (await c.get("/api/mission")).json()
        assert "start" not in m["allowed"]            # it would answer 409
        assert (await c.post("/api/mission/start")).status_code == 409
        deadline = time.monotonic() + 20
        while (await c.get("/api/replay")).json()["active"]:
            assert time.monotonic() < deadline, "replay still active after its end"
            await asyncio.sleep(0.1)
        assert "start" in (await c.get("/api/mission")).json()["allowed"]
        await asyncio.sleep(1.0)
    kinds = [e["kind"] for e in svc.runtime.recent_events]
    msgs = [e["message"] for e in svc.runtime.recent_events if e["kind"] == "replay"]
    assert any("end of the recording" in m for m in msgs), msgs
    assert "link_lost" not in kinds and "command_failed" not in kinds, kinds


async def test_download_of_the_growing_session_recording_is_a_consistent_snapshot(svc):
    rt = svc.runtime
    name = rt.paths.tlog.name
    stop = asyncio.Event()

    # The recorder writes all the while: heartbeats of a second ground station (recorded, else
    # ignored) arrive on the link from a socket of this test's (where the bridge's go).
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    receive = rt.bridge.links[0].transport.on_data

    async def grow():
        mav = mavlink.MAVLink(None, srcSystem=rt.bridge.config.gcs_system_id, srcComponent=190)
        while not stop.is_set():
            for _ in range(200):
                receive(bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav)),
                        peer.getsockname())
            await asyncio.sleep(0)

    task = asyncio.create_task(grow())
    try:
        async with httpx.AsyncClient(base_url=svc.base_url, timeout=10) as c:
            for _ in range(3):
                written = rt.bridge.stats().tlog_records
                r = await c.get(f"/api/recordings/{name}")
                assert r.status_code == 200
                assert int(r.headers["content-length"]) == len(r.content) > 0
                p = Path(rt.config.record_dir) / "copy.tlog"
                p.write_bytes(r.content)
                report = TlogReport()
                assert len(list(read_tlog(p, report))) > 0 and report.damage == []
                p.unlink()
                r = await c.get(f"/api/recordings/{name}/events")
                assert r.status_code == 200 and r.content.endswith(b"\n")
                assert rt.bridge.stats().tlog_records > written      # it grew meanwhile
    finally:
        stop.set()
        await task
        peer.close()


def test_snapshot_of_a_file_being_written_ends_on_a_record(tmp_path: Path):
    path = tmp_path / "g.tlog"
    w = TlogWriter(path)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav))
    for _ in range(100):
        w.write(frame)
    size = snapshot_size(path, known_end=w.snapshot())
    with open(path, "ab") as tail:            # a record half written after the snapshot
        tail.write(b"\x00\x00\x01")
    w.write(frame)
    data = b"".join(iter_file(path, size))
    w.close()
    assert len(data) == size == 100 * (8 + len(frame))
    lines = tmp_path / "e.events.jsonl"
    lines.write_bytes(b'{"a": 1}\n{"b": 2}\n{"c": ')
    assert snapshot_size(lines, lines=True) == len(b'{"a": 1}\n{"b": 2}\n')


def test_listing_reads_only_the_ends_of_each_recording(tmp_path: Path, monkeypatch):
    n = write_flight(tmp_path / "big.tlog", 300.0)     # ~6,300 records
    import mavlink_bridge.tlog as tlog

    def no_full_read(*a, **k):
        raise AssertionError("listing read a recording through")

    monkeypatch.setattr(tlog, "read_tlog", no_full_read)
    monkeypatch.setattr("mavlink_bridge.read_tlog", no_full_read)
    (rec,) = list_recordings(tmp_path)
    assert rec["duration_s"] == pytest.approx((n - 1) / 20.0, abs=1e-3)
    write_flight(tmp_path / "big.tlog", 1.0, t0=1.7e9 + 400)   # appended: the file changed
    (rec,) = list_recordings(tmp_path)
    assert rec["duration_s"] == pytest.approx(401.0, abs=1e-3)


async def test_http_port_in_use_leaves_no_recording_files(tmp_path: Path, idle_link: str):
    from service.serve_cli import run_serve

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = ServiceConfig(port=port, links=(idle_link,),
                            record_dir=tmp_path / "rec")
        with pytest.raises(ServiceConfigError, match="cannot listen"):
            await run_serve(cfg)
    assert not (tmp_path / "rec").exists() or list((tmp_path / "rec").iterdir()) == []


async def test_vehicle_port_in_use_leaves_no_recording_files(tmp_path: Path):
    from mavlink_bridge import LinkError
    from service.runtime import Runtime

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        rt = Runtime(ServiceConfig(links=(f"udpin://127.0.0.1:{port}",),
                                   record_dir=tmp_path / "rec"))
        with pytest.raises(LinkError):
            await rt.start()
        await rt.stop()
    assert not (tmp_path / "rec").exists() or list((tmp_path / "rec").iterdir()) == []
