"""Telemetry logs (.tlog): [8-byte big-endian uint64 µs since the Unix epoch] + [raw frame], ...

No header, no length field (PROTOCOL.md); pymavlink's ``mavutil.mavlink_connection(path)``,
``mavlogdump.py``, MAVExplorer and QGroundControl read the same layout. Reading stops at the first
damaged record (truncated tail, a byte that is not a start byte, a bad CRC, an implausible
timestamp) with one :class:`TlogDamaged` warning saying where and how many records were read.
"""

from __future__ import annotations

import struct
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from .codec import CRC_EXTRA, HEADER_V1, HEADER_V2, SIGNATURE_LEN, STX_V1, STX_V2, Message, _crc16
from .codec import mavlink as _mavlink
from .errors import TlogDamaged, TlogError

_STAMP = struct.Struct(">Q")
FLUSH_INTERVAL_S = 1.0
# Timestamps outside 2000..2100 mean the reader has lost the record boundaries.
_T_MIN_US = 946_684_800 * 1_000_000
_T_MAX_US = 4_102_444_800 * 1_000_000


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

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] | None = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self._last_flush = time.monotonic()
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
        now = time.monotonic()
        if self._dirty and self._file is not None and now - self._last_flush >= FLUSH_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()
            self._dirty = False
            self._last_flush = time.monotonic()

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


def _damage(path: Path, offset: int, count: int, why: str) -> None:
    warnings.warn(f"{path}: damaged at byte offset {offset} ({why}); read {count} record(s) "
                  "before it", TlogDamaged, stacklevel=3)


def read_tlog(path: str | Path) -> Iterator[TlogRecord]:
    """Yield the records of ``path`` in order; stop at damage with one :class:`TlogDamaged` warning.

    Frames of message ids the dialect does not know are yielded as pymavlink ``UNKNOWN_<id>``
    messages (their CRC cannot be checked).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise TlogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    mav = _mavlink.MAVLink(None)
    pos = 0
    count = 0
    n = len(data)
    while pos < n:
        if n - pos < _STAMP.size + 1:
            _damage(p, pos, count, f"truncated record: {n - pos} byte(s) left")
            return
        (usec,) = _STAMP.unpack_from(data, pos)
        if not _T_MIN_US <= usec <= _T_MAX_US:
            _damage(p, pos, count, f"implausible timestamp {usec} µs")
            return
        fpos = pos + _STAMP.size
        flen = _frame_length(data, fpos)
        if flen is None:
            _damage(p, fpos, count, f"byte 0x{data[fpos]:02x} is not a MAVLink start byte")
            return
        if flen < 0 or fpos + flen > n:
            _damage(p, pos, count, "truncated frame at the end of the file")
            return
        raw = data[fpos:fpos + flen]
        hdr = HEADER_V2 if raw[0] == STX_V2 else HEADER_V1
        msgid = (raw[7] | (raw[8] << 8) | (raw[9] << 16)) if hdr == HEADER_V2 else raw[5]
        extra = CRC_EXTRA.get(msgid)
        body_end = hdr + raw[1]
        if extra is not None and _crc16(bytes((extra,)), _crc16(raw[1:body_end])) != (
                raw[body_end] | (raw[body_end + 1] << 8)):
            _damage(p, fpos, count, f"bad CRC on message id {msgid}")
            return
        try:
            msg = mav.decode(bytearray(raw))
        except _mavlink.MAVError as exc:
            _damage(p, fpos, count, f"undecodable frame: {exc}")
            return
        yield TlogRecord(usec / 1_000_000, msg, raw, pos)
        count += 1
        pos = fpos + flen
