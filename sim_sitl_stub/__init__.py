"""sim_sitl_stub: MAVLink-speaking stub vehicles with PX4 and ArduPilot Copter personalities.

Stands on its own (imports nothing of ``service`` or ``mavlink_bridge``) and speaks only MAVLink 2
over real UDP, laid out like PX4 SITL: vehicle i (system id i + 1, component 1) sends from its own
socket to 127.0.0.1:(14540 + i) and answers the source of the last datagram it received.

In-process (tests)::

    from sim_sitl_stub import StubConfig, StubFleet, free_udp_base_port

    base = free_udp_base_port(4)
    async with StubFleet(4, StubConfig(time_scale=5.0), base_port=base,
                         autopilots=["px4", "px4", "ardupilot", "ardupilot"]) as fleet:
        ...                                   # a GCS listens on udpin://127.0.0.1:base + i
        await fleet.sleep(2.0)                # simulated seconds
        fleet.vehicles[0].state.position      # true local NED about the vehicle's own home
        await fleet.stop_vehicle(3)           # link loss / crash: silent, socket closed

CLI: ``python -m sim_sitl_stub --count 4 --autopilot mixed --time-scale 2``.
Module map: config (StubConfig), dynamics (point mass), control (autopilot behaviours),
personality / px4 / ardupilot (firmware rules), params (PARAM protocol table), telemetry
(message builders, stream scheduler), vehicle (socket + dispatch), clock, fleet, testing
(a pymavlink GCS for tests), bench (``python -m sim_sitl_stub.bench``).
"""

import os

os.environ.setdefault("MAVLINK20", "1")

from .config import StubConfig
from .errors import StubConfigError, StubError
from .fleet import StubFleet, free_udp_base_port
from .vehicle import StubState, StubVehicle


def _version() -> str:
    """The installed distribution's version; a source checkout that is not installed says so."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("formation-gcs")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()

__all__ = [
    "StubConfig",
    "StubConfigError",
    "StubError",
    "StubFleet",
    "StubState",
    "StubVehicle",
    "__version__",
    "free_udp_base_port",
]
