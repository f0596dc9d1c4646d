"""Frame parser and encoder: counts each kind of damage, decodes only what is wanted, signing."""

import os

os.environ.setdefault("MAVLINK20", "1")

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.codec import Encoder, FrameParser, signing_timestamp

KEY = bytes(range(32))


def _frames(n: int = 3, sysid: int = 1, key: bytes | None = None) -> list[bytes]:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp()
    out = []
    for i in range(n):
        m = mavlink.MAVLink_global_position_int_message(i, 470000000 + i, 80000000, 500000, 0,
                                                        100, 0, 0, 0)
        out.append(m.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


class Collect:
    def __init__(self) -> None:
        self.frames: list[tuple] = []
        self.errors: list[tuple[str, str]] = []

    def frame(self, *args) -> None:
        self.frames.append(args)

    def error(self, kind: str, detail: str) -> None:
        self.errors.append((kind, detail))


def test_valid_frames_decode_with_header_fields() -> None:
    c = Collect()
    p = FrameParser(c.frame, on_error=c.error)
    frames = _frames(3, sysid=9)
    assert p.feed(b"".join(frames), datagram=True) == 3
    assert [f[0] for f in c.frames] == [33, 33, 33]
    assert [(f[1], f[2], f[3]) for f in c.frames] == [(9, 1, 0), (9, 1, 1), (9, 1, 2)]
    assert c.frames[1][5].lat == 470000001
    assert c.frames[0][4] == frames[0]
    assert p.counters.frames_ok == 3 and not c.errors


def test_stream_mode_reassembles_split_frames() -> None:
    c = Collect()
    p = FrameParser(c.frame)
    data = b"".join(_frames(4))
    for i in range(0, len(data), 7):
        p.feed(data[i:i + 7])
    assert len(c.frames) == 4 and p.buffered == 0


def test_bad_crc_garbage_truncated_and_unknown_are_counted() -> None:
    c = Collect()
    p = FrameParser(c.frame, on_error=c.error)
    good = _frames(2)
    bad = bytearray(good[0])
    bad[-1] ^= 0xFF
    p.feed(bytes(bad), datagram=True)
    assert p.counters.bad_crc == 1
    assert p.counters.parse_errors == 0  # the rest of a bad frame is not a second error
    p.feed(b"\x01\x02garbage", datagram=True)
    assert p.counters.parse_errors == 1
    p.feed(good[1][:-3], datagram=True)  # truncated datagram
    assert p.counters.parse_errors >= 2
    # A well-formed frame with a message id no dialect here knows (42424).
    unknown = bytearray(good[1])
    unknown[7:10] = (42424).to_bytes(3, "little")
    p.feed(bytes(unknown), datagram=True)
    assert p.counters.unknown_ids == 1
    assert not c.frames
    p.feed(good[1], datagram=True)
    assert len(c.frames) == 1
    c2 = p.counters
    assert c2.bytes_ok + c2.bytes_skipped == c2.bytes_in
    kinds = {k for k, _ in c.errors}
    assert kinds == {"bad_crc", "parse_errors", "unknown_ids"}


def test_unwanted_messages_are_checked_but_not_decoded() -> None:
    c = Collect()
    p = FrameParser(c.frame, wanted={0})
    p.feed(b"".join(_frames(2)), datagram=True)
    assert [f[5] for f in c.frames] == [None, None]
    assert p.counters.frames_ok == 2 and p.counters.by_msgid == {33: 2}


def test_signing_accepts_key_rejects_unsigned_and_wrong_key() -> None:
    c = Collect()
    p = FrameParser(c.frame, on_error=c.error, signing_key=KEY)
    p.feed(b"".join(_frames(2, key=KEY)), datagram=True)
    assert len(c.frames) == 2 and c.frames[0][5].get_signed()
    p.feed(b"".join(_frames(2)), datagram=True)                        # unsigned
    p.feed(b"".join(_frames(2, sysid=3, key=bytes(32))), datagram=True)  # wrong key
    assert len(c.frames) == 2
    old = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)  # right key, a stale timestamp
    old.signing.secret_key, old.signing.sign_outgoing = KEY, True
    old.signing.timestamp = signing_timestamp() - 10 * 60 * 100_000
    p.feed(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(old), datagram=True)
    assert len(c.frames) == 2
    assert p.counters.signature_rejected == 5
    assert {k for k, _ in c.errors} == {"signature_rejected"}


def test_encoder_signs_and_peer_with_key_verifies() -> None:
    enc = Encoder(255, 190, signing_key=KEY)
    raw = enc.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    assert raw[2] & 1 and len(raw) == 10 + raw[1] + 2 + 13
    good = mavlink.MAVLink(None)
    good.signing.secret_key = KEY
    assert good.decode(bytearray(raw)).get_signed()
    wrong = mavlink.MAVLink(None)
    wrong.signing.secret_key = bytes(32)
    with pytest.raises(mavlink.MAVError, match="signature"):
        wrong.decode(bytearray(raw))


def test_bad_signing_key_length() -> None:
    with pytest.raises(ValueError, match="32 bytes"):
        Encoder(255, 190, signing_key=b"short")
