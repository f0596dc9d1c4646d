"""The MAVLink mission protocol of a stub vehicle: upload, download, clear, count, per type.

What PX4 (MavlinkMissionManager) and ArduPilot (MissionItemProtocol) answer, as a GCS sees it:

- MISSION_REQUEST_LIST -> MISSION_COUNT (0 when empty; ArduPilot's mission always holds its home
  as item 0, so its plan type counts 1 even when nothing was uploaded).
- MISSION_COUNT -> the upload handshake: MISSION_REQUEST_INT for seq 0, 1, ... as each item
  arrives, then MISSION_ACK (ACCEPTED). A count of 0 clears. A request not answered within
  ``RETRY_S`` is sent again; with no item for ``TIMEOUT_S`` the upload is abandoned
  (MISSION_ACK OPERATION_CANCELLED and a STATUSTEXT) and the stored list stays as it was.
- MISSION_REQUEST_INT -> MISSION_ITEM_INT, MISSION_REQUEST (the float form MAVProxy still sends)
  -> MISSION_ITEM; an unknown seq gets MISSION_ACK INVALID_SEQUENCE.
- MISSION_CLEAR_ALL -> MISSION_ACK (ACCEPTED); mission type ALL (255) clears every list.
- During an upload only the GCS that sent MISSION_COUNT is heard; its MISSION_ACK with an error
  (a cancel) ends the upload.

The stub stores and returns items; it does not fly AUTO missions. Times are whatever clock the
caller passes (the vehicle uses wall time: the handshake paces itself to the GCS, not to the
simulation), so the machine is tested without sleeping.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

MISSION, FENCE, RALLY, ALL = 0, 1, 2, 255
MISSION_TYPES = (MISSION, FENCE, RALLY)
ACCEPTED, NO_SPACE, INVALID_SEQUENCE, CANCELLED, UNSUPPORTED = 0, 4, 13, 15, 3
RETRY_S = 0.5
TIMEOUT_S = 5.0
MAX_ITEMS = 1000
# MISSION_ITEM_INT carries x/y of global frames in degE7; MISSION_ITEM in degrees.
GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})
LOCAL_SCALE = 1e4  # MISSION_ITEM_INT: local-frame x/y in metres * 1e4
FRAME_GLOBAL, CMD_NAV_WAYPOINT = 0, 16

Send = Callable[[Any], None]


@dataclass(frozen=True)
class MissionItem:
    """One item as MISSION_ITEM_INT holds it (x/y integers: degE7, or metres * 1e4 if local)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    mission_type: int = MISSION

    @classmethod
    def from_message(cls, msg: Any) -> MissionItem:
        """From MISSION_ITEM_INT, or from MISSION_ITEM (float x/y converted to the int form)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.frame in GLOBAL_FRAMES else LOCAL_SCALE
            x, y = round(x * scale), round(y * scale)
        return cls(
            msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
            (msg.param1, msg.param2, msg.param3, msg.param4), int(x), int(y), float(msg.z),
            getattr(msg, "mission_type", MISSION),
        )

    def float_xy(self) -> tuple[float, float]:
        scale = 1e7 if self.frame in GLOBAL_FRAMES else LOCAL_SCALE
        return self.x / scale, self.y / scale


@dataclass
class _Upload:
    partner: tuple[int, int]
    mission_type: int
    count: int
    items: list[MissionItem]
    last_activity: float
    last_request: float


class MissionProtocol:
    """Mission lists of one vehicle and the upload in progress, if any.

    ``home_item`` (ArduPilot) returns the item that is always seq 0 of the plan list.
    """

    def __init__(
        self,
        mav: Any,
        send: Send,
        statustext: Callable[[int, str], None],
        home_item: Callable[[], MissionItem] | None = None,
    ) -> None:
        self._mav = mav
        self._send = send
        self._statustext = statustext
        self._home_item = home_item
        self.lists: dict[int, list[MissionItem]] = {t: [] for t in MISSION_TYPES}
        self.upload: _Upload | None = None
        self._handlers: dict[str, Callable[[Any, float], None]] = {
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_ACK": self._on_ack,
        }

    @property
    def message_types(self) -> frozenset[str]:
        return frozenset(self._handlers)

    def handle(self, msg: Any, now: float) -> None:
        """One inbound mission message (already addressed to this vehicle)."""
        handler = self._handlers.get(msg.get_type())
        if handler is not None:
            handler(msg, now)

    def items(self, mission_type: int = MISSION) -> list[MissionItem]:
        """The list a GCS downloads (ArduPilot: home first)."""
        stored = self.lists[mission_type]
        if mission_type == MISSION and self._home_item is not None:
            home = self._home_item()
            return [home, *stored[1:]]
        return list(stored)

    def tick(self, now: float) -> None:
        """Re-request the awaited item, or give the upload up after TIMEOUT_S of silence."""
        up = self.upload
        if up is None:
            return
        if now - up.last_activity > TIMEOUT_S:
            self.upload = None
            self._statustext(4, "Mission upload timeout")  # MAV_SEVERITY_WARNING
            self._ack(up.partner, CANCELLED, up.mission_type)
        elif now - up.last_request >= RETRY_S:
            self._request_next(up, now)

    # ---- handlers -------------------------------------------------------------------------
    def _supported_type(self, msg: Any) -> int | None:
        """The message's mission type (MISSION when the field is absent, MAVLink 1), or None
        after answering MAV_MISSION_UNSUPPORTED for a type the stub does not store."""
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type not in MISSION_TYPES:
            self._ack(_sender(msg), UNSUPPORTED, mission_type)
            return None
        return mission_type

    def _on_request_list(self, msg: Any, now: float) -> None:
        mission_type = self._supported_type(msg)
        if mission_type is None:
            return
        self._send(
            self._mav.mission_count_encode(
                *_sender(msg), len(self.items(mission_type)), mission_type
            )
        )

    def _on_count(self, msg: Any, now: float) -> None:
        mission_type = self._supported_type(msg)
        if mission_type is None:
            return
        partner = _sender(msg)
        if msg.count > MAX_ITEMS:
            self._ack(partner, NO_SPACE, mission_type)
            return
        if msg.count == 0:
            self.upload = None
            self.lists[mission_type] = []
            self._ack(partner, ACCEPTED, mission_type)
            return
        # A new MISSION_COUNT restarts any upload in progress, as on both autopilots.
        self.upload = _Upload(partner, mission_type, msg.count, [], now, now)
        self._request_next(self.upload, now)

    def _on_item(self, msg: Any, now: float) -> None:
        up = self.upload
        if (up is None or getattr(msg, "mission_type", MISSION) != up.mission_type
                or _sender(msg) != up.partner):  # only the GCS that started the upload
            return
        expected = len(up.items)
        if msg.seq != expected:
            if msg.seq > expected:  # a lost item: ask for the one that is missing
                self._request_next(up, now)
            return  # msg.seq < expected: a duplicate of one already stored
        up.items.append(replace(MissionItem.from_message(msg), mission_type=up.mission_type))
        up.last_activity = now
        if len(up.items) < up.count:
            self._request_next(up, now)
            return
        self.lists[up.mission_type] = up.items
        self.upload = None
        self._ack(up.partner, ACCEPTED, up.mission_type)

    def _on_request(self, msg: Any, now: float) -> None:
        mission_type = self._supported_type(msg)
        if mission_type is None:
            return
        partner = _sender(msg)
        items = self.items(mission_type)
        if not 0 <= msg.seq < len(items):
            self._ack(partner, INVALID_SEQUENCE, mission_type)
            return
        item = items[msg.seq]
        p1, p2, p3, p4 = item.params
        if msg.get_type() == "MISSION_REQUEST_INT":
            out = self._mav.mission_item_int_encode(
                *partner, msg.seq, item.frame, item.command, item.current, item.autocontinue,
                p1, p2, p3, p4, item.x, item.y, item.z, mission_type,
            )
        else:
            x, y = item.float_xy()
            out = self._mav.mission_item_encode(
                *partner, msg.seq, item.frame, item.command, item.current, item.autocontinue,
                p1, p2, p3, p4, x, y, item.z, mission_type,
            )
        self._send(out)

    def _on_clear_all(self, msg: Any, now: float) -> None:
        mission_type = getattr(msg, "mission_type", MISSION)
        partner = _sender(msg)
        if mission_type == ALL:
            cleared: tuple[int, ...] = MISSION_TYPES
        elif mission_type in MISSION_TYPES:
            cleared = (mission_type,)
        else:
            self._ack(partner, UNSUPPORTED, mission_type)
            return
        for t in cleared:
            self.lists[t] = []
        if self.upload is not None and self.upload.mission_type in cleared:
            self.upload = None
        self._ack(partner, ACCEPTED, mission_type)

    def _on_ack(self, msg: Any, now: float) -> None:
        # A GCS ends a download with MISSION_ACK (nothing to do) and cancels an upload with a
        # non-ACCEPTED one (MAVSDK cancel_mission_upload): the stored list stays as it was.
        up = self.upload
        if up is not None and _sender(msg) == up.partner and msg.type != ACCEPTED:
            self.upload = None

    # ---- output ---------------------------------------------------------------------------
    def _request_next(self, up: _Upload, now: float) -> None:
        up.last_request = now
        self._send(
            self._mav.mission_request_int_encode(*up.partner, len(up.items), up.mission_type)
        )

    def _ack(self, partner: tuple[int, int], result: int, mission_type: int) -> None:
        self._send(self._mav.mission_ack_encode(*partner, result, mission_type))


def _sender(msg: Any) -> tuple[int, int]:
    return msg.get_srcSystem(), msg.get_srcComponent()


def home_item(home: tuple[float, float, float]) -> MissionItem:
    """ArduPilot's item 0: a waypoint at home, altitude AMSL (MAV_FRAME_GLOBAL)."""
    lat, lon, alt = home
    return MissionItem(
        0, FRAME_GLOBAL, CMD_NAV_WAYPOINT, 0, 1, (0.0, 0.0, 0.0, 0.0),
        round(lat * 1e7), round(lon * 1e7), float(alt),
    )
