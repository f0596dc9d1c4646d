"""Types at the bridge's seams: the MAVLink messages it reads and sends, peer addresses, and the
JSON-shaped data of events and statistics.

pymavlink ships no type information and builds its message classes per dialect at import
time, so the bridge does not name its classes. Each Protocol below lists the fields of one
message that the bridge reads (units as on the wire); :mod:`.codec`, the one module that
touches pymavlink's objects, hands out its messages under these names. A field the bridge starts
to read is added here first, so a typo in a field name is a type error, not an AttributeError
in flight. Imports nothing of its own package (a leaf, as starlette's ``types.py``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

Address = tuple[str | int, ...] | str
"""Where a peer is: a socket address ((host, port); IPv6 adds flow info and scope id) for UDP and
TCP, the device path for serial: stream transports have one peer, so theirs is a constant."""

JSONValue = (str | int | float | bool | None | Sequence["JSONValue"]
             | Mapping[str, "JSONValue"])
"""A value that serialises to JSON as it is: event data and per-source counts go to the API."""

JSONObject = dict[str, JSONValue]


class Message(Protocol):
    """Any MAVLink message, decoded or about to be sent (pymavlink's ``MAVLink_message``)."""

    def get_type(self) -> str: ...
    def get_msgId(self) -> int: ...
    def get_srcSystem(self) -> int: ...
    def get_srcComponent(self) -> int: ...
    def get_seq(self) -> int: ...
    def pack(self, mav: object, force_mavlink1: bool = False) -> bytes: ...


class Heartbeat(Message, Protocol):
    type: int              # MAV_TYPE
    autopilot: int         # MAV_AUTOPILOT
    base_mode: int         # MAV_MODE_FLAG bits
    custom_mode: int       # autopilot-specific mode number
    system_status: int     # MAV_STATE


class GlobalPositionInt(Message, Protocol):
    time_boot_ms: int
    lat: int               # degE7
    lon: int               # degE7
    alt: int               # mm AMSL
    relative_alt: int      # mm above home
    vx: int                # cm/s, north
    vy: int                # cm/s, east
    vz: int                # cm/s, down


class LocalPositionNed(Message, Protocol):
    time_boot_ms: int
    x: float               # m, the vehicle's own LOCAL_NED
    y: float
    z: float
    vx: float              # m/s
    vy: float
    vz: float


class HomePosition(Message, Protocol):
    latitude: int          # degE7
    longitude: int         # degE7
    altitude: int          # mm AMSL
    x: float               # m, home in the vehicle's LOCAL_NED
    y: float
    z: float


class Timesync(Message, Protocol):
    tc1: int               # ns; 0 in a request
    ts1: int               # ns; the requester's time, echoed in the reply


class ExtendedSysState(Message, Protocol):
    landed_state: int      # MAV_LANDED_STATE


class SysStatus(Message, Protocol):
    voltage_battery: int   # mV; UINT16_MAX: unknown
    battery_remaining: int  # %; -1: unknown


class BatteryStatus(Message, Protocol):
    id: int
    voltages: Sequence[int]  # mV per cell; UINT16_MAX: no cell
    battery_remaining: int   # %; -1: unknown


class Attitude(Message, Protocol):
    time_boot_ms: int
    roll: float            # rad
    pitch: float
    yaw: float


class Statustext(Message, Protocol):
    severity: int          # MAV_SEVERITY
    text: str | bytes      # pymavlink decodes to str; a raw constructor holds bytes


class CommandAck(Message, Protocol):
    command: int           # MAV_CMD
    result: int            # MAV_RESULT
    target_system: int     # the GCS the ACK is for (0: any)
