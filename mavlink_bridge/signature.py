"""MAVLink 2 signature checks on the bridge's own per-stream timestamps.

pymavlink's ``check_signature`` records a frame's timestamp for its stream *before* it compares
the signature. One wrongly signed frame with a future timestamp and the sender ids of a vehicle
(anyone on its radio channel can send one) then makes every later genuine frame of that vehicle
"older" and rejected, for as long as the bridge runs: a lockout of a real vehicle. Here the
signature is checked first and a stream's timestamp moves only on a frame that carries a good
one (MAVLink spec, "Message Signing": timestamps per (link id, system id, component id) stream,
strictly increasing; a stream's first frame accepted if at most one minute behind the local
timestamp; the local timestamp follows the newest correctly signed frame).

A vehicle whose clock is more than that minute behind is rejected, as the spec says (else any
frame captured earlier could be replayed to a bridge that has not heard the stream yet). The
link keeps sending such a sender its signed heartbeat (:class:`~mavlink_bridge.link.Link`):
a vehicle following the spec takes the newer timestamp of a good frame as its own, so its next
frames are in the window and it joins.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections.abc import Callable
from enum import Enum

#: The spec's window for a stream's first frame: one minute, in 10 µs units.
NEW_STREAM_WINDOW = 60 * 100_000
#: Signing timestamps count 10 µs units since 2015-01-01 00:00 UTC.
SIGNING_EPOCH = 1420070400.0
_SIGNATURE_LEN = 13
_FLAG_SIGNED = 0x01


def signing_timestamp(t_unix: float | None = None) -> int:
    """MAVLink 2 signing timestamp (10 µs units since 2015-01-01) of ``t_unix`` (default now)."""
    return int(((time.time() if t_unix is None else t_unix) - SIGNING_EPOCH) * 100_000)


class Verdict(Enum):
    """What :meth:`SignatureCheck.check` made of a frame."""

    ACCEPTED = "accepted"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"     # another key, or damaged / forged
    REPLAYED = "replayed"               # good signature, not newer than the stream's last frame
    BEHIND = "clock behind"             # good signature, a new stream > 1 min behind ours


class SignatureCheck:
    """The signing state of one link: the key, every stream's newest accepted timestamp."""

    def __init__(self, key: bytes, clock: Callable[[], float] = time.time) -> None:
        if not isinstance(key, bytes | bytearray) or len(key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {type(key).__name__} of length "
                             f"{len(key) if hasattr(key, '__len__') else '?'}")
        self._key = bytes(key)
        self._clock = clock
        self._streams: dict[tuple[int, int, int], int] = {}
        #: The newest timestamp of a correctly signed frame accepted on this link (0: none yet).
        self.newest = 0
        #: The timestamp of the last frame checked (0: none yet), for the caller's messages.
        self.last_timestamp = 0

    @property
    def local(self) -> int:
        """This link's signing timestamp: the clock's, or the newest accepted if that is later."""
        return max(signing_timestamp(self._clock()), self.newest)

    def behind_s(self, timestamp: int) -> float:
        """How many seconds ``timestamp`` is behind this link's timestamp."""
        return (self.local - timestamp) / 100_000

    def check(self, frame: bytes, sysid: int, compid: int) -> Verdict:
        """Whether ``frame`` (one whole MAVLink frame, CRC already checked) is accepted; the
        stream's timestamp advances only when it is."""
        if len(frame) < 10 + 2 + _SIGNATURE_LEN or frame[0] != 0xFD \
                or not frame[2] & _FLAG_SIGNED:
            return Verdict.UNSIGNED
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        self.last_timestamp = timestamp
        digest = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, frame[-6:]):
            return Verdict.BAD_SIGNATURE
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return Verdict.REPLAYED
        elif timestamp + NEW_STREAM_WINDOW < self.local:
            return Verdict.BEHIND
        self._streams[stream] = timestamp
        self.newest = max(self.newest, timestamp)
        return Verdict.ACCEPTED
