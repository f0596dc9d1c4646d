"""Session recordings: ``<record-dir>/<UTC timestamp>.tlog`` + ``.events.jsonl`` beside it.

The .tlog is written by the bridge (all MAVLink traffic); this module names the files, writes the
JSON-lines log of mission, controller and solver events (one object per line, flushed per line so
a crash loses nothing), and lists what is on disk for the API.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from service.errors import NotFound

if TYPE_CHECKING:
    from service.mission.plan import FlightPlan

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
        self._closed = False

    def write(self, record: dict[str, Any]) -> None:
        # The file is created by its first record, not before: a service that fails to start
        # leaves no empty .events.jsonl behind.
        if self.path is None or self._closed:
            return
        if self._file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("a", encoding="utf-8")
        line = json.dumps({"t_unix": time.time(), **record}, default=_jsonable, allow_nan=False)
        self._file.write(line + "\n")
        self._file.flush()

    def close(self) -> None:
        self._closed = True
        if self._file is not None:
            self._file.close()
            self._file = None


def plan_record(plan: FlightPlan, t0: float, what: str, dt: float,
                time_scale: float) -> dict[str, Any]:
    """A flight plan as the events log keeps it: sampled every ``dt`` (what a replay in shadow
    mode shows again)."""
    t = np.arange(0.0, plan.duration + dt, dt)
    pos, vel = plan.reference.sample(t)
    return {"kind": "plan", "what": what, "t": t0, "time_scale": time_scale,
            "sysids": list(plan.sysids), "offsets": plan.offsets.round(4).tolist(),
            "dt": dt, "positions": pos.round(4).tolist(), "velocities": vel.round(4).tolist()}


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


_SPANS: dict[Path, tuple[int, int, float | None]] = {}   # path -> (size, mtime_ns, duration)


def _tlog_duration(path: Path, stat: os.stat_result) -> float | None:
    """Seconds between the first and last record, from the two ends of the file only (a 60 MB
    recording is not read through), remembered while the file does not change."""
    from mavlink_bridge.tlog import tlog_time_span

    key = (stat.st_size, stat.st_mtime_ns)
    cached = _SPANS.get(path)
    if cached is not None and cached[:2] == key:
        return cached[2]
    span = tlog_time_span(path)
    duration = None if span is None else max(0.0, float(span[1] - span[0]))
    _SPANS[path] = (*key, duration)
    return duration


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
            "duration_s": _tlog_duration(path, stat) if with_duration else None,
        })
    return out


def snapshot_size(path: Path, *, lines: bool = False, known_end: int | None = None) -> int:
    """How many bytes of ``path`` to serve as a consistent snapshot of a file that may be
    growing: ``known_end`` (the writer's position after a flush: a record boundary) if given and
    within the file, else the size now; for a JSON-lines file cut after the last newline."""
    size = path.stat().st_size
    if known_end is not None and known_end <= size:
        size = known_end
    if lines and size:
        with path.open("rb") as fh:
            back = min(size, 1 << 20)
            fh.seek(size - back)
            chunk = fh.read(back)
        cut = chunk.rfind(b"\n")
        size = size - back + cut + 1 if cut >= 0 else (size if back < size else 0)
    return size


def iter_file(path: Path, size: int, chunk: int = 1 << 16) -> Iterator[bytes]:
    """The first ``size`` bytes of ``path``, in chunks (what a snapshot download sends)."""
    with path.open("rb") as fh:
        left = size
        while left > 0:
            data = fh.read(min(chunk, left))
            if not data:
                return
            left -= len(data)
            yield data
