"""sim_sitl_stub.mission: the mission protocol state machine, and both personalities over UDP."""

import os

os.environ.setdefault("MAVLINK20", "1")

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_sitl_stub import StubConfig
from sim_sitl_stub.mission import (
    ACCEPTED,
    CANCELLED,
    FENCE,
    INVALID_SEQUENCE,
    MISSION,
    RALLY,
    RETRY_S,
    TIMEOUT_S,
    MissionProtocol,
    home_item,
)
from sim_sitl_stub.testing import GcsLink, one_vehicle

pytestmark = pytest.mark.timeout(60)

HOME = StubConfig().home
GCS = (255, 190)


class Wire:
    """Collects what the machine sends; builds what a GCS would send (as parsed messages)."""

    def __init__(self) -> None:
        self.sent: list[Any] = []
        self.texts: list[str] = []
        self.vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.gcs = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])

    def msg(self, name: str, *args: Any) -> Any:
        """An inbound message as the vehicle's parser would hand it over."""
        out = getattr(self.gcs, f"{name}_encode")(*args)
        buf = out.pack(self.gcs)
        return mavlink.MAVLink(None).decode(bytearray(buf))

    def types(self) -> list[str]:
        return [m.get_type() for m in self.sent]

    def machine(self, home: bool = False) -> MissionProtocol:
        return MissionProtocol(
            self.vehicle,
            self.sent.append,
            lambda sev, text: self.texts.append(text),
            (lambda: home_item(HOME)) if home else None,
        )


def waypoint(wire: Wire, seq: int, north_deg: float, mission_type: int = MISSION) -> Any:
    return wire.msg(
        "mission_item_int", 1, 1, seq, 6, 16, 0, 1, 0, 0, 0, float("nan"),
        round((HOME[0] + north_deg) * 1e7), round(HOME[1] * 1e7), 10.0 + seq, mission_type,
    )


def upload(wire: Wire, m: MissionProtocol, n: int, mission_type: int = MISSION) -> None:
    m.handle(wire.msg("mission_count", 1, 1, n, mission_type), 0.0)
    for seq in range(n):
        req = wire.sent[-1]
        assert req.get_type() == "MISSION_REQUEST_INT" and req.seq == seq
        assert req.mission_type == mission_type
        m.handle(waypoint(wire, seq, 1e-4 * seq, mission_type), 0.1 * seq)
    ack = wire.sent[-1]
    assert ack.get_type() == "MISSION_ACK"
    assert (ack.type, ack.mission_type) == (ACCEPTED, mission_type)
    assert (ack.target_system, ack.target_component) == GCS


def test_empty_list_counts_zero_for_every_type() -> None:
    wire = Wire()
    m = wire.machine()
    for t in (MISSION, FENCE, RALLY):
        m.handle(wire.msg("mission_request_list", 1, 1, t), 0.0)
        count = wire.sent[-1]
        assert (count.get_type(), count.count, count.mission_type) == ("MISSION_COUNT", 0, t)


def test_upload_then_download_returns_the_same_items_in_both_forms() -> None:
    wire = Wire()
    m = wire.machine()
    upload(wire, m, 3)
    m.handle(wire.msg("mission_request_list", 1, 1, MISSION), 1.0)
    assert wire.sent[-1].count == 3
    m.handle(wire.msg("mission_request_int", 1, 1, 2, MISSION), 1.0)
    item = wire.sent[-1]
    assert item.get_type() == "MISSION_ITEM_INT"
    assert (item.seq, item.command, item.frame, item.z) == (2, 16, 6, 12.0)
    assert item.x == round((HOME[0] + 2e-4) * 1e7)
    m.handle(wire.msg("mission_request", 1, 1, 1, MISSION), 1.0)
    legacy = wire.sent[-1]
    assert legacy.get_type() == "MISSION_ITEM"
    assert legacy.x == pytest.approx(HOME[0] + 1e-4, abs=1e-7)
    m.handle(wire.msg("mission_request_int", 1, 1, 3, MISSION), 1.0)
    assert (wire.sent[-1].get_type(), wire.sent[-1].type) == ("MISSION_ACK", INVALID_SEQUENCE)
    # The fence list is separate.
    m.handle(wire.msg("mission_request_list", 1, 1, FENCE), 1.0)
    assert wire.sent[-1].count == 0


def test_clear_all_per_type_and_all() -> None:
    wire = Wire()
    m = wire.machine()
    upload(wire, m, 2, MISSION)
    upload(wire, m, 1, RALLY)
    m.handle(wire.msg("mission_clear_all", 1, 1, MISSION), 2.0)
    assert (wire.sent[-1].get_type(), wire.sent[-1].type) == ("MISSION_ACK", ACCEPTED)
    assert m.items(MISSION) == [] and len(m.items(RALLY)) == 1
    m.handle(wire.msg("mission_clear_all", 1, 1, 255), 2.0)
    assert m.items(RALLY) == []


def test_lost_item_is_requested_again_and_duplicates_are_ignored() -> None:
    wire = Wire()
    m = wire.machine()
    m.handle(wire.msg("mission_count", 1, 1, 2, MISSION), 0.0)
    m.tick(RETRY_S / 2)
    assert wire.types() == ["MISSION_REQUEST_INT"]
    m.tick(RETRY_S + 0.01)  # the GCS did not answer: ask again for seq 0
    assert wire.types() == ["MISSION_REQUEST_INT"] * 2 and wire.sent[-1].seq == 0
    m.handle(waypoint(wire, 0, 0.0), 0.6)
    m.handle(waypoint(wire, 0, 0.0), 0.61)  # duplicate: no new request
    assert len(wire.sent) == 3 and wire.sent[-1].seq == 1
    m.handle(waypoint(wire, 1, 1e-4), 0.7)
    assert wire.sent[-1].get_type() == "MISSION_ACK" and len(m.items()) == 2


def test_silent_gcs_cancels_the_upload_and_keeps_the_old_list() -> None:
    wire = Wire()
    m = wire.machine()
    upload(wire, m, 1)
    m.handle(wire.msg("mission_count", 1, 1, 4, MISSION), 10.0)
    m.handle(waypoint(wire, 0, 0.0), 10.1)
    m.tick(10.1 + TIMEOUT_S + 0.1)
    ack = wire.sent[-1]
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", CANCELLED)
    assert m.upload is None and len(m.items()) == 1
    assert any("timeout" in t for t in wire.texts)


def test_count_zero_clears_and_ardupilot_keeps_home_as_item_zero() -> None:
    wire = Wire()
    m = wire.machine(home=True)
    m.handle(wire.msg("mission_request_list", 1, 1, MISSION), 0.0)
    assert wire.sent[-1].count == 1  # home
    m.handle(wire.msg("mission_request_int", 1, 1, 0, MISSION), 0.0)
    home = wire.sent[-1]
    assert (home.x, home.y, home.z) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7), HOME[2])
    upload(wire, m, 3)
    items = m.items()
    assert len(items) == 3 and items[0].z == HOME[2] and items[1].z == 11.0
    m.handle(wire.msg("mission_count", 1, 1, 0, MISSION), 1.0)
    assert wire.sent[-1].type == ACCEPTED and len(m.items()) == 1


def test_upload_hears_only_its_gcs_and_a_cancel_ends_it() -> None:
    wire = Wire()
    m = wire.machine()
    upload(wire, m, 1)
    m.handle(wire.msg("mission_count", 1, 1, 2, MISSION), 0.0)
    other = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    stray = other.mission_item_int_encode(1, 1, 0, 6, 16, 0, 1, 0, 0, 0, 0, 0, 0, 1.0)
    m.handle(mavlink.MAVLink(None).decode(bytearray(stray.pack(other))), 0.1)
    assert m.upload is not None and m.upload.items == []  # another GCS's item is not taken
    m.handle(wire.msg("mission_ack", 1, 1, CANCELLED, MISSION), 0.2)
    assert m.upload is None and len(m.items()) == 1  # cancelled: the old list stays
    m.tick(100.0)
    assert wire.sent[-1].get_type() == "MISSION_REQUEST_INT"  # nothing more after the cancel


async def _download(gcs: GcsLink, mission_type: int = MISSION) -> list[Any]:
    mark = gcs.mark()
    gcs.conn.mav.mission_request_list_send(1, 1, mission_type)
    count = await gcs.recv("MISSION_COUNT", since=mark)
    items = []
    for seq in range(count.count):
        mark = gcs.mark()
        gcs.conn.mav.mission_request_int_send(1, 1, seq, mission_type)
        items.append(await gcs.recv("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, since=mark))
    gcs.conn.mav.mission_ack_send(1, 1, ACCEPTED, mission_type)
    return items


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_pymavlink_upload_download_clear_on_both_personalities(autopilot: str) -> None:
    async with one_vehicle(autopilot) as (_, gcs):  # type: ignore[arg-type]
        before = await _download(gcs)
        assert len(before) == (1 if autopilot == "ardupilot" else 0)
        mark = gcs.mark()
        gcs.conn.mav.mission_count_send(1, 1, 3, MISSION)
        for seq in range(3):
            req = await gcs.recv("MISSION_REQUEST_INT", lambda m, s=seq: m.seq == s, since=mark)
            assert req.mission_type == MISSION
            mark = gcs.mark()
            gcs.conn.mav.mission_item_int_send(
                1, 1, seq, 6, 16, 0, 1, 0, 0, 0, 0,
                round((HOME[0] + 1e-4 * seq) * 1e7), round(HOME[1] * 1e7), 15.0, MISSION,
            )
        ack = await gcs.recv("MISSION_ACK", since=mark)
        assert ack.type == ACCEPTED
        items = await _download(gcs)
        assert len(items) == 3
        assert items[2].x == round((HOME[0] + 2e-4) * 1e7) and items[2].z == 15.0
        if autopilot == "ardupilot":
            assert items[0].z == pytest.approx(HOME[2])  # home, not the uploaded item 0
        mark = gcs.mark()
        gcs.conn.mav.mission_clear_all_send(1, 1, MISSION)
        assert (await gcs.recv("MISSION_ACK", since=mark)).type == ACCEPTED
        assert len(await _download(gcs)) == (1 if autopilot == "ardupilot" else 0)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_autopilot_version_advertises_mission_int(autopilot: str) -> None:
    async with one_vehicle(autopilot) as (_, gcs):  # type: ignore[arg-type]
        mark = gcs.mark()
        ack = await gcs.command(1, 512, 148)
        assert ack.result == 0
        version = await gcs.recv("AUTOPILOT_VERSION", since=mark)
        for cap in (
            mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
            mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
            mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
        ):
            assert version.capabilities & cap
