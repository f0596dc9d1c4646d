"""Telemetry logs (.tlog): [8-byte big-endian uint64 µs since the Unix epoch] + [raw frame], ...

No header, no length field (PROTOCOL.md); pymavlink's ``mavutil.mavlink_connection(path)``,
``mavlogdump.py``, MAVExplorer and QGroundControl read the same layout. After a damaged record
(a byte that is not a start byte, a bad CRC, an implausible timestamp) the reader resynchronises
on the next plausible record and says what it skipped (:class:`TlogReport`); a truncated tail
ends the file.
"""

from __future__ import annotations

import struct
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from .clock import MONOTONIC, Clock
from .codec import CRC_EXTRA, HEADER_V1, HEADER_V2, SIGNATURE_LEN, STX_V1, STX_V2, x25_crc
from .codec import mavlink as _mavlink
from .errors import TlogDamaged, TlogError
from .types import Message

_STAMP = struct.Struct(">Q")
FLUSH_INTERVAL_S = 1.0
# Timestamps outside 2000..2100 mean the reader has lost the record boundaries; so does one
# far from the previous record's (a flipped high byte would otherwise stall a replay for days).
_T_MIN_US = 946_684_800 * 1_000_000
_T_MAX_US = 4_102_444_800 * 1_000_000
_BACK_US = 60 * 1_000_000
_AHEAD_US = 3600 * 1_000_000


@dataclass(frozen=True)
class TlogRecord:
    """One record: ``t_unix`` (s), the decoded ``msg``, the ``raw`` frame, its file ``offset``."""

    t_unix: float
    msg: Message
    raw: bytes
    offset: int


class TlogWriter:
    """Appends records; the OS sees the data at least every ``FLUSH_INTERVAL_S`` (a crash loses at
    most the last second): ``write`` flushes when due and the bridge calls :meth:`flush_if_due`
    from its 1 Hz housekeeping so a quiet link is flushed too."""

    def __init__(self, path: str | Path, clock: Clock = MONOTONIC) -> None:
        self.path = Path(path)
        self._clock = clock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] | None = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self._last_flush = clock.now()
        self._dirty = False
        self.records = 0

    def write(self, raw_frame: bytes, t_unix: float | None = None) -> None:
        f = self._file
        if f is None:
            raise TlogError(f"{self.path}: write after close")
        t = time.time() if t_unix is None else t_unix
        f.write(_STAMP.pack(int(t * 1_000_000)))
        f.write(raw_frame)
        self.records += 1
        self._dirty = True
        self.flush_if_due()

    def flush_if_due(self) -> None:
        now = self._clock.now()
        if self._dirty and self._file is not None and now - self._last_flush >= FLUSH_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
            self._dirty = False
            self._last_flush = self._clock.now()

    def snapshot(self) -> int:
        """Flush and return the file's size: the end of the last whole record (a reader may
        copy that many bytes while the writer goes on)."""
        f = self._file
        if f is None:
            return self.path.stat().st_size if self.path.exists() else 0
        self.flush()
        return f.tell()

    def close(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.flush()
            f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _frame_length(data: bytes, pos: int) -> int | None:
    """Length of the frame at ``pos`` from its header (-1: header cut off; None: no start byte)."""
    stx = data[pos]
    if stx == STX_V2:
        if pos + 3 > len(data):
            return -1
        return HEADER_V2 + data[pos + 1] + 2 + (SIGNATURE_LEN if data[pos + 2] & 1 else 0)
    if stx == STX_V1:
        if pos + 2 > len(data):
            return -1
        return HEADER_V1 + data[pos + 1] + 2
    return None


@dataclass(frozen=True)
class TlogDamage:
    """One damaged stretch: where it starts, how many bytes were skipped, why."""

    offset: int
    skipped_bytes: int
    why: str


@dataclass
class TlogReport:
    """What :func:`read_tlog` read and what it had to skip (filled as it goes)."""

    records: int = 0
    damage: list[TlogDamage] = field(default_factory=list)

    @property
    def skipped_bytes(self) -> int:
        return sum(d.skipped_bytes for d in self.damage)

    def summary(self, path: str | Path) -> str:
        shown = ", ".join(f"{d.offset} ({d.why}; {d.skipped_bytes} byte(s) skipped)"
                          for d in self.damage[:5])
        more = f" and {len(self.damage) - 5} more" if len(self.damage) > 5 else ""
        return (f"{path}: damaged in {len(self.damage)} place(s), {self.skipped_bytes} byte(s) "
                f"skipped, {self.records} record(s) read; damaged at byte offset {shown}{more}")


def _plausible_stamp(usec: int, last_usec: int | None) -> bool:
    if not _T_MIN_US <= usec <= _T_MAX_US:
        return False
    return last_usec is None or last_usec - _BACK_US <= usec <= last_usec + _AHEAD_US


class _Reader:
    """Record-by-record parsing of one file's bytes, with resynchronisation after damage."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.mav = _mavlink.MAVLink(None)

    def record_at(self, pos: int, last_usec: int | None,
                  strict: bool) -> tuple[TlogRecord | None, int, str]:
        """(record, next position, "") or (None, offset of the damage, why). ``strict``: only
        frames whose CRC can be checked (used while resynchronising)."""
        data, n = self.data, len(self.data)
        if n - pos < _STAMP.size + 1:
            return None, pos, f"truncated record: {n - pos} byte(s) left"
        (usec,) = _STAMP.unpack_from(data, pos)
        if not _plausible_stamp(usec, last_usec):
            return None, pos, f"implausible timestamp {usec} µs"
        fpos = pos + _STAMP.size
        flen = _frame_length(data, fpos)
        if flen is None:
            return None, fpos, f"byte 0x{data[fpos]:02x} is not a MAVLink start byte"
        if flen < 0 or fpos + flen > n:
            return None, pos, "truncated frame at the end of the file"
        raw = data[fpos:fpos + flen]
        hdr = HEADER_V2 if raw[0] == STX_V2 else HEADER_V1
        if len(raw) < hdr + 2:
            return None, fpos, "truncated header"
        msgid = (raw[7] | (raw[8] << 8) | (raw[9] << 16)) if hdr == HEADER_V2 else raw[5]
        extra = CRC_EXTRA.get(msgid)
        if extra is None and strict:
            return None, fpos, f"unknown message id {msgid}"
        body_end = hdr + raw[1]
        if extra is not None and x25_crc(bytes((extra,)), x25_crc(raw[1:body_end])) != (
                raw[body_end] | (raw[body_end + 1] << 8)):
            return None, fpos, f"bad CRC on message id {msgid}"
        try:
            msg = self.mav.decode(bytearray(raw))
        except _mavlink.MAVError as exc:
            return None, fpos, f"undecodable frame: {exc}"
        return TlogRecord(usec / 1_000_000, msg, raw, pos), fpos + flen, ""

    def resync(self, pos: int, last_usec: int | None) -> tuple[TlogRecord, int] | None:
        """The next record after ``pos`` with a plausible timestamp and a frame whose CRC
        checks: candidates are start bytes 8 bytes after a possible record start."""
        data, n = self.data, len(self.data)
        i = pos + _STAMP.size + 1
        while i < n:
            j2 = data.find(b"\xfd", i)
            j1 = data.find(b"\xfe", i)
            cands = [j for j in (j1, j2) if j >= 0]
            if not cands:
                return None
            j = min(cands)
            rec, nxt, _ = self.record_at(j - _STAMP.size, last_usec, strict=True)
            if rec is not None:
                return rec, nxt
            i = j + 1
        return None


def read_tlog(path: str | Path, report: TlogReport | None = None) -> Iterator[TlogRecord]:
    """Yield the records of ``path`` in order, resynchronising after damage.

    After a damaged record reading continues at the next record with a plausible timestamp (in
    2000..2100 and no more than a minute before or an hour after the last good one) and a frame
    whose CRC checks. What was skipped goes into ``report`` (offsets, bytes, why); without a
    ``report`` one :class:`TlogDamaged` warning at the end says it. Frames of message ids the
    dialect does not know are yielded as pymavlink ``UNKNOWN_<id>`` messages (their CRC cannot
    be checked).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise TlogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    rep = report if report is not None else TlogReport()
    reader = _Reader(data)
    pos, n = 0, len(data)
    last_usec: int | None = None
    while pos < n:
        rec, nxt, why = reader.record_at(pos, last_usec, strict=False)
        if rec is None:
            found = reader.resync(pos, last_usec)
            end = found[0].offset if found is not None else n
            rep.damage.append(TlogDamage(nxt, end - pos, why))
            if found is None:
                break
            rec, nxt = found
        yield rec
        rep.records += 1
        last_usec = round(rec.t_unix * 1_000_000)
        pos = nxt
    if report is None and rep.damage:
        warnings.warn(rep.summary(p), TlogDamaged, stacklevel=2)


CHECK_BYTES = 64 * 1024


def _first_record(data: bytes) -> tuple[TlogRecord | None, str]:
    reader = _Reader(data)
    rec, _, why = reader.record_at(0, None, strict=False)
    if rec is not None:
        return rec, ""
    found = reader.resync(0, None)
    return (found[0] if found is not None else None), why


def check_tlog(path: str | Path) -> None:
    """Raise :class:`TlogError` saying why ``path`` is not a readable .tlog (missing, empty, or
    no record with a plausible timestamp and a valid frame in its first 64 KiB)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = fh.read(CHECK_BYTES)
    except OSError as exc:
        raise TlogError(f"{p.name}: cannot read: {exc.strerror or exc}") from exc
    if not data:
        raise TlogError(f"{p.name}: the file is empty (no records)")
    rec, why = _first_record(data)
    if rec is None:
        raise TlogError(f"{p.name}: not a .tlog: no MAVLink record (8-byte timestamp + frame "
                        f"with a valid CRC) in the first {len(data)} byte(s); at offset 0: {why}")


def tlog_time_span(path: str | Path, tail_bytes: int = 16 * 1024) -> tuple[float, float] | None:
    """(first, last) record time of ``path`` from its first and last records only, without
    reading the file in between; None if neither end holds a record."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(CHECK_BYTES)
            size = fh.seek(0, 2)
            start = max(0, size - tail_bytes)
            fh.seek(start)
            tail = fh.read()
    except OSError:
        return None
    first, _ = _first_record(head)
    if first is None:
        return None
    reader = _Reader(tail)
    last: TlogRecord | None = None
    pos = 0 if start == 0 else -1
    if pos < 0:
        # The tail starts mid-record: the first plausible record chained to the end wins.
        found = reader.resync(0, None)
        if found is None:
            return first.t_unix, first.t_unix
        last, pos = found
    while pos < len(tail):
        rec, nxt, _ = reader.record_at(pos, None, strict=False)
        if rec is None:
            found = reader.resync(pos, None)
            if found is None:
                break
            rec, nxt = found
        last, pos = rec, nxt
    return first.t_unix, (last.t_unix if last is not None else first.t_unix)
