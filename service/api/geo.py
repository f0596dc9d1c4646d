"""Latitude/longitude in request bodies -> fleet NED, converted once here at the edge.

The conversion is the bridge's own (mavlink_bridge/frames.py), around the live fleet's origin:
until that origin is known (fixed in the config, or set by the first vehicle's global position)
a lat/lon cannot be placed, and the request is refused with 409 saying so.
"""

from __future__ import annotations

from mavlink_bridge.frames import LocalTangentPlane
from service.errors import Conflict
from service.station import Station

NO_ORIGIN = ("the fleet origin is not known yet, so latitude/longitude cannot be converted to "
             "the fleet frame: wait until a vehicle reports a global position, or set origin = "
             "[lat, lon, alt_amsl] in the service config; or give positions in fleet NED")


def fleet_plane(rt: Station) -> LocalTangentPlane:
    origin = rt.fleet_origin()
    if origin is None:
        raise Conflict(NO_ORIGIN)
    return LocalTangentPlane.from_origin(origin)
