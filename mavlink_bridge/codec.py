"""MAVLink 2 framing, checking, decoding and encoding on top of pymavlink's generated dialect.

The parser splits frames itself instead of using ``MAVLink.parse_buffer`` so that each kind of
damage is counted separately (bad CRC, garbage / truncated bytes, unknown message ids, rejected
signatures) and so that frames the bridge does not use are not decoded at all: pymavlink's
decoder is pure Python and decoding is most of the ingest cost. Every input byte ends up either
in an accepted frame (``bytes_ok``), skipped (``bytes_skipped``), or still buffered waiting for
the rest of a frame (stream links only), which the fuzz tests check.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import struct
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from operator import itemgetter
from typing import TYPE_CHECKING, Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as _dialect

from .signature import SignatureCheck, Verdict, signing_timestamp
from .types import Message

if TYPE_CHECKING:
    from typing_extensions import Buffer

# pymavlink's generated MAVLink 2 dialect. It is untyped: the rest of the bridge reads its
# messages through the Protocols of mavlink_bridge.types, and only this module (the seam)
# handles pymavlink's objects as they are.
mavlink = _dialect

try:  # pymavlink depends on fastcrc; fall back to its own (slow) CRC if it is missing.
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover
    def _crc16(data: Buffer, initial: int | None = None) -> int:
        crc = mavlink.x25crc()
        if initial is not None:
            crc.crc = initial
        crc.accumulate(data)
        return int(crc.crc)


def x25_crc(data: bytes | bytearray, initial: int | None = None) -> int:
    """MAVLink's CRC-16/MCRF4XX of ``data``, continuing from ``initial`` (the frame checksum)."""
    return _crc16(data, initial)

STX_V2 = 0xFD
STX_V1 = 0xFE
_STX = (b"\xfd", b"\xfe")
HEADER_V2 = 10
HEADER_V1 = 6
SIGNATURE_LEN = 13
MAX_FRAME = HEADER_V2 + 255 + 2 + SIGNATURE_LEN

CRC_EXTRA: dict[int, int] = {mid: cls.crc_extra for mid, cls in mavlink.mavlink_map.items()}
MSG_ID: dict[str, int] = {cls.msgname: mid for mid, cls in mavlink.mavlink_map.items()}

# (msgid, sysid, compid, seq, raw frame, decoded message or None when not wanted)
FrameHandler = Callable[[int, int, int, int, bytes, Message | None], None]
ErrorHandler = Callable[[str, str], None]

ERROR_KINDS = ("bad_crc", "parse_errors", "unknown_ids", "signature_rejected")


class _MessageClass(Protocol):
    """A pymavlink message class: how its payload is laid out (for the fast decoder)."""

    orders: list[int]
    lengths: list[int]
    fieldtypes: list[str]
    unpacker: struct.Struct

    def __call__(self, *fields: Any) -> Any: ...


# (message class, payload unpacker, wire order -> field order, payload size)
_FastEntry = tuple[_MessageClass, struct.Struct, Callable[[tuple[Any, ...]], tuple[Any, ...]], int]


def _fast_entry(cls: _MessageClass) -> _FastEntry | None:
    """Decoding plan for messages of scalar fields only (no arrays, no strings), or None."""
    if len(cls.orders) < 2 or sum(cls.lengths) != len(cls.lengths):
        return None
    if any(t.startswith("char") for t in cls.fieldtypes):
        return None
    return cls, cls.unpacker, itemgetter(*cls.orders), cls.unpacker.size


# The parser has already checked the CRC; this skips pymavlink's second pass over the frame and
# its per-field Python loops (the bulk of the ingest cost for positions at 50 Hz x 64 vehicles).
_FAST = {mid: e for mid, cls in mavlink.mavlink_map.items() if (e := _fast_entry(cls)) is not None}


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) != 32:
        raise ValueError(f"signing_key must be 32 bytes, got {type(key).__name__} of length "
                         f"{len(key) if hasattr(key, '__len__') else '?'}")
    return bytes(key)


@dataclass
class ParserCounters:
    """Counts kept by one :class:`FrameParser`."""

    frames_ok: int = 0
    bad_crc: int = 0
    parse_errors: int = 0        # garbage runs, truncated frames, bad flags, undecodable payloads
    unknown_ids: int = 0
    signature_rejected: int = 0  # unsigned or wrongly signed frames while signing is on
    unsigned: int = 0            # ... of which unsigned
    bad_signature: int = 0       # ... of which signed with another key or replayed (old stamp)
    bytes_in: int = 0
    bytes_ok: int = 0
    bytes_skipped: int = 0
    by_msgid: dict[int, int] = field(default_factory=dict)


class FrameParser:
    """Splits a byte stream (or datagrams) into checked MAVLink frames.

    ``wanted`` limits decoding to those message ids (others are still checked, counted and passed
    on raw with ``msg=None``); ``None`` decodes everything. With a ``signing_key`` (or a link's
    shared ``signature`` state) only correctly signed frames with a fresh timestamp pass
    (:mod:`.signature`; pymavlink's own check is not used: a forged frame could lock a stream
    out). ``on_stale`` is told of a correctly signed frame whose timestamp was refused (the
    sender's clock is behind: it may catch up from the bridge's own signed frames).
    """

    def __init__(self, on_frame: FrameHandler, *, on_error: ErrorHandler | None = None,
                 wanted: Collection[int] | None = None, signing_key: bytes | None = None,
                 signature: SignatureCheck | None = None,
                 on_stale: Callable[[Verdict, float], None] | None = None) -> None:
        self._on_frame = on_frame
        self._on_error = on_error
        self._on_stale = on_stale
        self._wanted = frozenset(wanted) if wanted is not None else None
        self._buf = bytearray()
        self.counters = ParserCounters()
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = False
        if signature is None and signing_key is not None:
            signature = SignatureCheck(_check_key(signing_key))
        self._signature = signature
        self.signing = signature is not None

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the rest of a frame (stream mode)."""
        return len(self._buf)

    def _error(self, kind: str, detail: str) -> None:
        if self._on_error is not None:
            self._on_error(kind, detail)

    def _skip_garbage(self, buf: bytes | bytearray, i: int, n: int) -> int:
        """Skip a run of non-STX bytes starting at ``i``; returns the next STX index (or n)."""
        j2 = buf.find(_STX[0], i)
        j1 = buf.find(_STX[1], i)
        j = min(x for x in (j1, j2, n) if x >= 0)
        c = self.counters
        c.parse_errors += 1
        c.bytes_skipped += j - i
        self._error("parse_errors", f"{j - i} byte(s) of garbage (no MAVLink start byte)")
        return j

    def feed(self, data: bytes | bytearray | memoryview, *, datagram: bool = False) -> int:
        """Parse ``data``; calls ``on_frame`` for every good frame; returns how many were found.

        ``datagram=True`` treats the end of ``data`` as the end of the input (UDP): an incomplete
        frame there is counted as truncated instead of being kept for the next call.
        """
        c = self.counters
        c.bytes_in += len(data)
        if self._buf:
            self._buf += data
            buf: bytes | bytearray = self._buf
        else:
            buf = bytes(data)
        n = len(buf)
        i = 0
        found = 0
        wanted = self._wanted
        while i < n:
            b = buf[i]
            if b == STX_V2:
                if n - i < HEADER_V2:
                    if not datagram:
                        break
                    i = self._truncated(i, n)
                    continue
                plen = buf[i + 1]
                incompat = buf[i + 2]
                if incompat & 0xFE:
                    c.parse_errors += 1
                    c.bytes_skipped += 1
                    self._error("parse_errors", f"unknown incompat_flags 0x{incompat:02x}")
                    i += 1
                    continue
                hdr = HEADER_V2
                flen = HEADER_V2 + plen + 2 + (SIGNATURE_LEN if incompat & 1 else 0)
                seq = buf[i + 4]
                sysid = buf[i + 5]
                compid = buf[i + 6]
                msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            elif b == STX_V1:
                if n - i < HEADER_V1:
                    if not datagram:
                        break
                    i = self._truncated(i, n)
                    continue
                plen = buf[i + 1]
                incompat = 0
                hdr = HEADER_V1
                flen = HEADER_V1 + plen + 2
                seq = buf[i + 2]
                sysid = buf[i + 3]
                compid = buf[i + 4]
                msgid = buf[i + 5]
            else:
                i = self._skip_garbage(buf, i, n)
                continue
            if n - i < flen:
                if not datagram:
                    break
                i = self._truncated(i, n)
                continue
            crc_extra = CRC_EXTRA.get(msgid)
            if crc_extra is None:
                # A frame of a message this dialect lacks cannot be CRC-checked. Skip it whole only
                # when its end lands on a plausible boundary; otherwise the start byte was noise.
                end = i + flen
                c.unknown_ids += 1
                self._error("unknown_ids", f"unknown message id {msgid} from {sysid}/{compid}")
                if end == n or buf[end] in (STX_V1, STX_V2):
                    c.bytes_skipped += flen
                    i = end
                else:
                    i = self._resync(buf, i, flen)
                continue
            body_end = i + hdr + plen
            crc = _crc16(bytes((crc_extra,)), _crc16(buf[i + 1:body_end]))
            if crc != buf[body_end] | (buf[body_end + 1] << 8):
                c.bad_crc += 1
                self._error("bad_crc", f"bad CRC on message id {msgid} from {sysid}/{compid}")
                i = self._resync(buf, i, flen)
                continue
            frame = bytes(buf[i:i + flen])
            i += flen
            if self._signature is not None and not self._signed_ok(frame, msgid, sysid, compid):
                continue
            msg: Message | None = None
            fast = _FAST.get(msgid)
            if fast is not None and (wanted is None or msgid in wanted):
                cls, unpacker, getter, size = fast
                payload = frame[hdr:hdr + plen]
                if plen != size:  # MAVLink 2 drops trailing zeros; newer peers may add fields
                    payload = payload[:size] if plen > size else payload + bytes(size - plen)
                # pymavlink's own decoder fills these private fields too (re-packing, signing).
                raw_msg = cls(*getter(unpacker.unpack(payload)))
                raw_msg._msgbuf = bytearray(frame)
                raw_msg._payload = payload
                raw_msg._crc = crc
                raw_msg._header = mavlink.MAVLink_header(
                    msgid, incompat if hdr == HEADER_V2 else 0, 0, plen, seq, sysid, compid)
                msg = raw_msg
            elif wanted is None or msgid in wanted:
                try:
                    msg = self._mav.decode(bytearray(frame))
                except mavlink.MAVError as exc:
                    c.parse_errors += 1
                    c.bytes_skipped += flen
                    self._error("parse_errors", f"message id {msgid}: {exc}")
                    continue
            if msg is not None and self._signature is not None:
                # What pymavlink's decoder records after its own check (not used: see above).
                signed: Any = msg
                signed._signed = True
                signed._link_id = frame[-13]
            c.frames_ok += 1
            c.bytes_ok += flen
            c.by_msgid[msgid] = c.by_msgid.get(msgid, 0) + 1
            found += 1
            self._on_frame(msgid, sysid, compid, seq, frame, msg)
        if i < n:
            self._buf = bytearray(buf[i:])
        elif self._buf:
            self._buf = bytearray()
        return found

    def _signed_ok(self, frame: bytes, msgid: int, sysid: int, compid: int) -> bool:
        """Whether ``frame`` passes the link's signature check; counts and reports it if not."""
        assert self._signature is not None
        verdict = self._signature.check(frame, sysid, compid)
        if verdict is Verdict.ACCEPTED:
            return True
        c = self.counters
        c.signature_rejected += 1
        c.bytes_skipped += len(frame)
        detail = verdict.value
        if verdict is Verdict.UNSIGNED:
            c.unsigned += 1
        else:
            c.bad_signature += 1
        if verdict in (Verdict.REPLAYED, Verdict.BEHIND):
            behind_s = self._signature.behind_s(self._signature.last_timestamp)
            detail = f"{detail}: timestamp {behind_s:.1f} s behind the link's"
            if self._on_stale is not None:
                self._on_stale(verdict, behind_s)
        self._error("signature_rejected", f"message id {msgid} from {sysid}/{compid}: {detail}")
        return False

    def _resync(self, buf: bytes | bytearray, i: int, flen: int) -> int:
        """After a rejected frame at ``i``: continue at the next start byte inside it (the one at
        ``i`` may have been noise), else after it. Bytes passed over belong to the rejected frame
        (already counted), not to a new garbage run."""
        end = i + flen
        nxt = [j for j in (buf.find(_STX[0], i + 1, end), buf.find(_STX[1], i + 1, end)) if j >= 0]
        j = min(nxt) if nxt else end
        self.counters.bytes_skipped += j - i
        return j

    def _truncated(self, i: int, n: int) -> int:
        c = self.counters
        c.parse_errors += 1
        c.bytes_skipped += 1
        self._error("parse_errors", f"truncated frame ({n - i} byte(s) at the end of a datagram)")
        return i + 1


class Encoder:
    """Packs outbound messages with one sequence counter, optionally signed (MAVLink 2 signing)."""

    def __init__(self, system_id: int, component_id: int, *, signing_key: bytes | None = None,
                 link_id: int = 0) -> None:
        self._floor = 0
        if not (1 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"bad source ids {system_id}/{component_id}")
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing_key is not None:
            s = self._mav.signing
            s.secret_key = _check_key(signing_key)
            s.sign_outgoing = True
            s.link_id = link_id & 0xFF
            s.timestamp = signing_timestamp()

    @property
    def signing(self) -> bool:
        return bool(self._mav.signing.sign_outgoing)

    def follow(self, timestamp: int) -> None:
        """Sign what is sent from now on with timestamps after ``timestamp``."""
        self._floor = max(self._floor, timestamp + 1)

    def encode(self, msg: Message) -> bytes:
        """Frame ``msg`` (MAVLink 2) with the next sequence number; returns the raw bytes."""
        mav = self._mav
        if mav.signing.sign_outgoing:
            # Keep the signing clock at least at wall time so a restarted GCS is not "in the past",
            # and after the newest good frame received (the spec's rule: a vehicle whose clock is
            # ahead of ours still accepts us, one behind takes ours and catches up).
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(), self._floor)
        raw = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return raw
