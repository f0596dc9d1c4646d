"""mavlink_bridge.signature: the signature is checked before a stream's timestamp moves, the
spec's one-minute window for new streams, replays refused; and how a link uses it."""

import asyncio
import time

from fake_vehicle import FakeVehicle
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_bridge import Bridge, BridgeConfig
from mavlink_bridge.codec import Encoder, FrameParser
from mavlink_bridge.signature import (
    NEW_STREAM_WINDOW,
    SignatureCheck,
    Verdict,
    signing_timestamp,
)

KEY = bytes(range(32))
MINUTE = 60 * 100_000


class Vehicle:
    """Signed heartbeats of one sender, its signing clock set by hand (10 µs units)."""

    def __init__(self, timestamp: int, *, key: bytes = KEY, sysid: int = 1) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.signing.secret_key = key
        self.mav.signing.sign_outgoing = True
        self.mav.signing.timestamp = timestamp

    def frame(self) -> bytes:
        return bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(self.mav))


def forged(frame: bytes, timestamp: int) -> bytes:
    """``frame`` with another signing timestamp and its signature left as it was (bad)."""
    return frame[:-12] + timestamp.to_bytes(6, "little") + frame[-6:]


def test_a_forged_future_timestamp_does_not_lock_the_stream_out() -> None:
    check = SignatureCheck(KEY)
    vehicle = Vehicle(signing_timestamp())
    assert check.check(vehicle.frame(), 1, 1) is Verdict.ACCEPTED
    future = signing_timestamp() + 365 * 24 * 60 * MINUTE
    assert check.check(forged(vehicle.frame(), future), 1, 1) is Verdict.BAD_SIGNATURE
    assert check.newest < future
    for _ in range(3):                      # the vehicle's next frames still pass
        assert check.check(vehicle.frame(), 1, 1) is Verdict.ACCEPTED


def test_a_replayed_good_frame_is_refused() -> None:
    check = SignatureCheck(KEY)
    vehicle = Vehicle(signing_timestamp())
    first, second = vehicle.frame(), vehicle.frame()
    assert check.check(first, 1, 1) is Verdict.ACCEPTED
    assert check.check(second, 1, 1) is Verdict.ACCEPTED
    assert check.check(second, 1, 1) is Verdict.REPLAYED       # the same frame again
    assert check.check(first, 1, 1) is Verdict.REPLAYED        # an older one
    assert check.check(vehicle.frame(), 1, 1) is Verdict.ACCEPTED


def test_a_new_stream_may_start_up_to_a_minute_behind_not_more() -> None:
    check = SignatureCheck(KEY)
    now = signing_timestamp()
    assert check.check(Vehicle(now - MINUTE // 2, sysid=1).frame(), 1, 1) is Verdict.ACCEPTED
    assert check.check(Vehicle(now - 5 * MINUTE, sysid=2).frame(), 2, 1) is Verdict.BEHIND
    assert check.behind_s(now - 5 * MINUTE) >= 299.0
    # Having taken the bridge's timestamp (from its signed heartbeat), it is in the window.
    assert check.check(Vehicle(check.local + 1, sysid=2).frame(), 2, 1) is Verdict.ACCEPTED
    assert NEW_STREAM_WINDOW == MINUTE


def test_unsigned_and_wrong_key_frames_are_refused_and_change_nothing() -> None:
    check = SignatureCheck(KEY)
    unsigned = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    raw = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(unsigned))
    assert check.check(raw, 1, 1) is Verdict.UNSIGNED
    late = signing_timestamp() + 10 * MINUTE
    assert check.check(Vehicle(late, key=bytes(32)).frame(), 1, 1) is Verdict.BAD_SIGNATURE
    assert check.newest == 0
    assert check.check(Vehicle(signing_timestamp()).frame(), 1, 1) is Verdict.ACCEPTED


def test_the_local_timestamp_follows_the_newest_good_frame() -> None:
    """A vehicle whose clock is ahead moves the link's timestamp: what the bridge sends then
    carries it, so that vehicle (and any other that follows the bridge's time) accepts it."""
    check = SignatureCheck(KEY)
    ahead = signing_timestamp() + 60 * MINUTE
    assert check.check(Vehicle(ahead).frame(), 1, 1) is Verdict.ACCEPTED
    assert check.local >= ahead
    enc = Encoder(255, 190, signing_key=KEY)
    enc.follow(check.newest)
    raw = enc.encode(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    assert int.from_bytes(raw[-12:-6], "little") > ahead


def test_the_parser_delivers_the_good_frames_around_a_forged_one() -> None:
    frames: list[bytes] = []
    errors: list[str] = []
    parser = FrameParser(lambda *f: frames.append(f[4]), on_error=lambda k, d: errors.append(d),
                         signing_key=KEY, wanted={0})
    vehicle = Vehicle(signing_timestamp())
    good, later = vehicle.frame(), vehicle.frame()
    parser.feed(good, datagram=True)
    parser.feed(forged(vehicle.frame(), signing_timestamp() + 100 * MINUTE), datagram=True)
    parser.feed(later, datagram=True)
    parser.feed(good, datagram=True)                         # replayed
    assert frames == [good, later]
    c = parser.counters
    assert (c.signature_rejected, c.bad_signature, c.unsigned) == (2, 2, 0)
    assert "bad signature" in errors[0] and "replayed" in errors[1]


async def test_a_signed_sender_whose_clock_is_behind_is_sent_the_bridge_heartbeat() -> None:
    """Its frames are refused (replay protection), but the bridge's signed heartbeat reaches
    it, from which a vehicle following the spec takes the newer time."""
    async with Bridge(BridgeConfig(links=("udpin://127.0.0.1:0",), signing_key=KEY)) as bridge:
        port = bridge.links[0].transport.local_address[1]
        fake = FakeVehicle(1, ("127.0.0.1", port), signing_key=KEY)
        fake.mav.signing.timestamp = signing_timestamp() - 5 * MINUTE
        await fake.open()
        try:
            deadline = time.monotonic() + 10
            while not any(m.get_type() == "HEARTBEAT" for m in fake.received):
                assert time.monotonic() < deadline, "no heartbeat from the bridge"
                await asyncio.sleep(0.05)
            assert not bridge.vehicles
            assert bridge.stats().links[bridge.links[0].name].bad_signature > 0
        finally:
            await fake.close()
