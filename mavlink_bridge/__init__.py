"""mavlink_bridge: the asyncio ground-side MAVLink 2 bridge of formation-gcs.

    async with Bridge(BridgeConfig(links=("udpin://0.0.0.0:14550",))) as bridge:
        ids = await bridge.wait_for_vehicles(4, timeout_s=30)
        outcomes = await bridge.for_all("arm", ids)          # {sysid: CommandOutcome}
        bridge.send_acceleration(ids[0], (1.0, 0.0, 0.0))    # fleet NED, m/s²
        state = bridge.snapshot()[ids[0]]                    # VehicleState, fleet NED

Layers, one per module: url -> transport (udp, tcp, serial_port, replay) -> codec -> link ->
vehicle / autopilot / commands / messages / frames -> bridge; admission (who joins the fleet),
plausibility (fixes that cannot be flown), signing (key files), tlog and events on the side.
MAVLink 2 is forced before pymavlink is imported anywhere in this package.
"""

import os

os.environ.setdefault("MAVLINK20", "1")

from .autopilot import PX4, ArduCopter, Autopilot, CommandSpec
from .bridge import OPS, Bridge
from .codec import Encoder, FrameParser, ParserCounters
from .commands import CommandOutcome
from .config import BridgeConfig, BridgeStats
from .errors import (
    BridgeError,
    LinkError,
    LinkURLError,
    TlogDamaged,
    TlogError,
    UnknownVehicleError,
)
from .events import BridgeEvent, EventBus
from .frames import LocalTangentPlane
from .link import LinkStats
from .replay import ReplayTransport
from .tlog import TlogRecord, TlogWriter, read_tlog
from .url import LinkURL, parse_link_url
from .vehicle import VehicleState


def _version() -> str:
    """The installed distribution's version; a source checkout that is not installed says so."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("formation-gcs")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()

__all__ = [
    "OPS", "PX4", "ArduCopter", "Autopilot", "Bridge", "BridgeConfig", "BridgeError", "BridgeEvent",
    "BridgeStats", "CommandOutcome", "CommandSpec", "Encoder", "EventBus", "FrameParser",
    "LinkError", "LinkStats", "LinkURL", "LinkURLError", "LocalTangentPlane", "ParserCounters",
    "ReplayTransport", "TlogDamaged", "TlogError", "TlogRecord", "TlogWriter",
    "UnknownVehicleError", "VehicleState", "__version__", "parse_link_url", "read_tlog",
]
