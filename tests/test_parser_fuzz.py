"""Property tests of the parsing path: random bytes and mutated frames never crash it, the byte
accounting stays consistent, and valid frames interleaved with garbage still decode."""

import os

os.environ.setdefault("MAVLINK20", "1")

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge.codec import _FAST, CRC_EXTRA, FrameParser, _crc16

_MAV = mavlink.MAVLink(None, srcSystem=5, srcComponent=1)


def _valid(i: int) -> bytes:
    m = mavlink.MAVLink_local_position_ned_message(i, float(i), 2.0, -3.0, 0.5, 0.0, 0.0)
    _MAV.seq = i & 0xFF
    return m.pack(_MAV)


VALID = [_valid(i) for i in range(32)]
# Garbage never contains a start byte here, so it cannot swallow a following valid frame; the
# start-byte case is covered by the mutated-frame test (which only asserts consistency).
garbage = st.binary(max_size=64).map(
    lambda b: b.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x01"))


def _check_accounting(p: FrameParser) -> None:
    c = p.counters
    assert c.bytes_ok + c.bytes_skipped + p.buffered == c.bytes_in
    assert c.frames_ok == sum(c.by_msgid.values())


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.booleans())
def test_random_bytes_never_crash(data: bytes, datagram: bool) -> None:
    got: list = []
    p = FrameParser(lambda *a: got.append(a))
    p.feed(data, datagram=datagram)
    _check_accounting(p)
    assert p.counters.frames_ok == len(got)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(garbage, st.integers(0, 31)), min_size=1, max_size=12),
       st.booleans(), st.integers(1, 50))
def test_valid_frames_survive_interleaved_garbage(parts: list, stream: bool, chunk: int) -> None:
    got: list = []
    p = FrameParser(lambda *a: got.append(a))
    data = b"".join(g + VALID[i] for g, i in parts)
    n_chunks = 0
    if stream:
        for k in range(0, len(data), chunk):
            p.feed(data[k:k + chunk])
            n_chunks += 1
    else:
        for g, i in parts:  # one datagram per part
            p.feed(g + VALID[i], datagram=True)
    assert [f[4] for f in got] == [VALID[i] for _, i in parts]
    assert [f[5].time_boot_ms for f in got] == [i for _, i in parts]
    c = p.counters
    runs = sum(1 for g, _ in parts if g)
    # One parse error per garbage run; a run split across stream chunks may count once per piece.
    assert runs <= c.parse_errors <= runs + n_chunks
    assert c.bad_crc == 0 and c.unknown_ids == 0
    _check_accounting(p)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 31), st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)),
                                    min_size=1, max_size=4), st.booleans())
def test_mutated_frames_are_counted_and_next_frame_decodes(i: int, flips: list,
                                                           stream: bool) -> None:
    frame = bytearray(VALID[i])
    for pos, val in flips:
        frame[pos % len(frame)] = val
    got: list = []
    p = FrameParser(lambda *a: got.append(a))
    tail = VALID[(i + 1) % 32]
    if stream:
        # Enough trailing filler to complete any header a mutated length byte made up.
        p.feed(bytes(frame) + tail + b"\x00" * 300)
    else:
        p.feed(bytes(frame), datagram=True)
        p.feed(tail, datagram=True)
    _check_accounting(p)
    decoded = [f[4] for f in got]
    assert decoded[-1] == tail
    assert set(decoded) <= {VALID[i], tail}
    if bytes(frame) != VALID[i]:
        # Every byte after the start byte is CRC-covered: a changed frame cannot pass, and its
        # rejection must show in a counter.
        assert decoded == [tail]
        c = p.counters
        assert c.bad_crc + c.parse_errors + c.unknown_ids >= 1


FAST_IDS = sorted(_FAST)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(FAST_IDS), st.data())
def test_fast_decoder_matches_pymavlink(msgid: int, data: st.DataObject) -> None:
    """The parser's own decoder for scalar-only messages gives what pymavlink's decode gives,
    for any payload bytes and any (truncated or extended) MAVLink 2 payload length."""
    size = _FAST[msgid][3]
    payload = data.draw(st.binary(min_size=1, max_size=min(255, size + 8)))
    header = bytes((0xFD, len(payload), 0, 0, 7, 42, 1, msgid & 0xFF, (msgid >> 8) & 0xFF,
                    msgid >> 16))
    crc = _crc16(bytes((CRC_EXTRA[msgid],)), _crc16(header[1:] + payload))
    frame = header + payload + crc.to_bytes(2, "little")
    got: list = []
    FrameParser(lambda *a: got.append(a[5])).feed(frame, datagram=True)
    ref = mavlink.MAVLink(None).decode(bytearray(frame))
    (mine,) = got
    assert type(mine) is type(ref)
    for name in ref.get_fieldnames():
        a, b = getattr(mine, name), getattr(ref, name)
        assert repr(a) == repr(b), name  # repr: NaN == NaN, -0.0 != 0.0
    assert mine.get_srcSystem() == 42 and mine.get_seq() == 7
    assert bytes(mine.get_msgbuf()) == frame
