"""sim_sitl_stub: MAVLink-speaking stub vehicles with PX4 and ArduPilot Copter personalities.

Stands on its own (imports nothing of ``service`` or ``mavlink_bridge``) and speaks only MAVLink 2
over UDP, laid out like PX4 SITL: vehicle i sends to 127.0.0.1:(14540 + i).
"""

import os

os.environ.setdefault("MAVLINK20", "1")

from .config import StubConfig
from .errors import StubConfigError, StubError
from .fleet import StubFleet, free_udp_base_port
from .vehicle import StubState, StubVehicle

__all__ = [
    "StubConfig",
    "StubConfigError",
    "StubError",
    "StubFleet",
    "StubState",
    "StubVehicle",
    "free_udp_base_port",
]
