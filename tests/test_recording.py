"""service.recording: session file names, the JSON-lines events log, listing."""

import json
import struct
from datetime import UTC, datetime
from pathlib import Path

import pytest

from service.recording import (
    EventLog,
    RecordingNotFound,
    events_path_for,
    list_recordings,
    read_events,
    resolve,
    session_paths,
)


def test_session_paths_are_timestamped_and_unique(tmp_path: Path):
    now = datetime(2026, 12, 13, 10, 0, 5, tzinfo=UTC)
    a = session_paths(tmp_path, now)
    assert a.tlog.name == "20261213T100005Z.tlog"
    assert a.events.name == "20261213T100005Z.events.jsonl"
    a.tlog.touch()
    b = session_paths(tmp_path, now)
    assert b.tlog.name == "20261213T100005Z-2.tlog"
    assert events_path_for(b.tlog) == b.events


def test_event_log_is_flushed_per_line(tmp_path: Path):
    path = tmp_path / "x.events.jsonl"
    log = EventLog(path)
    log.write({"kind": "mission_state", "message": "idle -> preparing"})
    # Readable before close: a crash loses nothing already written.
    lines = path.read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["kind"] == "mission_state"
    log.write({"kind": "tick", "inputs": {"1": [0.0, 1.0, 0.0]}})
    log.close()
    events = read_events(path)
    assert [e["kind"] for e in events] == ["mission_state", "tick"]
    assert all("t_unix" in e for e in events)


def test_event_log_refuses_nan(tmp_path: Path):
    log = EventLog(tmp_path / "y.events.jsonl")
    with pytest.raises(ValueError):
        log.write({"value": float("nan")})
    log.close()


def test_torn_last_line_is_ignored(tmp_path: Path):
    path = tmp_path / "z.events.jsonl"
    path.write_text('{"kind": "a"}\n{"kind": "b"}\n{"kind": "c", "mess')
    assert [e["kind"] for e in read_events(path)] == ["a", "b"]


def test_listing_and_resolving(tmp_path: Path):
    tlog = tmp_path / "20261213T100005Z.tlog"
    # Two HEARTBEAT-sized records would need real frames; an empty-but-valid tlog lists fine.
    tlog.write_bytes(b"")
    events_path_for(tlog).write_text("{}\n")
    (tmp_path / "other.txt").write_text("not a recording")
    recs = list_recordings(tmp_path)
    assert [r["name"] for r in recs] == [tlog.name]
    assert recs[0]["events"] == "20261213T100005Z.events.jsonl"
    assert recs[0]["duration_s"] is None and recs[0]["size_bytes"] == 0
    assert resolve(tmp_path, tlog.name) == tlog
    for bad in ("../etc/passwd.tlog", "other.txt", "missing.tlog", ".hidden.tlog"):
        with pytest.raises(RecordingNotFound):
            resolve(tmp_path, bad)
    assert struct.calcsize(">Q") == 8
