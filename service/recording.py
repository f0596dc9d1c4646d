"""Session recordings: ``<record-dir>/<UTC timestamp>.tlog`` + ``.events.jsonl`` beside it.

The .tlog is written by the bridge (all MAVLink traffic); this module names the files, writes the
JSON-lines log of mission, controller and solver events (one object per line, flushed per line so
a crash loses nothing), and lists what is on disk for the API.
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from service.errors import NotFound

EVENTS_SUFFIX = ".events.jsonl"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*\.tlog$")


class RecordingNotFound(NotFound):
    """No recording with that name (HTTP 404)."""


@dataclass(frozen=True)
class SessionPaths:
    tlog: Path
    events: Path


def session_paths(record_dir: Path, now: datetime | None = None) -> SessionPaths:
    """Fresh file names for a session (UTC timestamp, made unique if the second is taken)."""
    record_dir.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")
    stem, n = stamp, 1
    while ((record_dir / f"{stem}.tlog").exists()
           or (record_dir / f"{stem}{EVENTS_SUFFIX}").exists()):
        n += 1
        stem = f"{stamp}-{n}"
    return SessionPaths(record_dir / f"{stem}.tlog", record_dir / f"{stem}{EVENTS_SUFFIX}")


def events_path_for(tlog: Path) -> Path:
    return tlog.with_name(tlog.name[: -len(".tlog")] + EVENTS_SUFFIX)


class EventLog:
    """Append-only JSON-lines writer."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._file: IO[str] | None = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = path.open("a", encoding="utf-8")

    def write(self, record: dict[str, Any]) -> None:
        if self._file is None:
            return
        line = json.dumps({"t_unix": time.time(), **record}, default=_jsonable, allow_nan=False)
        self._file.write(line + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, set | frozenset | tuple):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def read_events(path: Path) -> list[dict[str, Any]]:
    """Every complete line of an events log (a torn last line is ignored)."""
    out: list[dict[str, Any]] = []
    with path.open(encoding="utf-8") as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return out


def resolve(record_dir: Path, name: str) -> Path:
    """Path of recording ``name`` in ``record_dir``; refuses anything but a plain file name."""
    if not _NAME.match(name) or "/" in name or ".." in name:
        raise RecordingNotFound(f"no recording named {name!r}")
    path = record_dir / name
    if not path.is_file():
        raise RecordingNotFound(f"no recording named {name!r}")
    return path


def _tlog_duration(path: Path) -> float | None:
    """Seconds between the first and last timestamp (8-byte big-endian µs headers)."""
    from mavlink_bridge import read_tlog

    first = last = None
    try:
        for rec in read_tlog(path):
            if first is None:
                first = rec.t_unix
            last = rec.t_unix
    except Exception:
        return None
    if first is None or last is None:
        return None
    return float(last - first)


def list_recordings(record_dir: Path, with_duration: bool = True) -> list[dict[str, Any]]:
    if not record_dir.is_dir():
        return []
    out = []
    for path in sorted(record_dir.glob("*.tlog")):
        stat = path.stat()
        events = events_path_for(path)
        out.append({
            "name": path.name, "size_bytes": stat.st_size,
            "created": datetime.fromtimestamp(stat.st_mtime, UTC).isoformat(),
            "events": events.name if events.is_file() else None,
            "duration_s": _tlog_duration(path) if with_duration else None,
        })
    return out
