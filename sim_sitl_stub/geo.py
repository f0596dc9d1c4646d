"""Flat-earth conversion between a vehicle's local NED frame and WGS-84 latitude/longitude.

Flat-earth (equirectangular about the origin) is what PX4's and ArduPilot's own local-frame
projections reduce to over a few kilometres, and it is exactly invertible, so GLOBAL_POSITION_INT
and LOCAL_POSITION_NED of a stub vehicle agree to the rounding of the 1e-7 degree integers.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0


def ned_to_geodetic(
    origin: tuple[float, float, float], north: float, east: float, down: float
) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt AMSL m) of the point ``(north, east, down)`` metres from origin."""
    lat0, lon0, alt0 = origin
    lat = lat0 + math.degrees(north / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - down


def geodetic_to_ned(
    origin: tuple[float, float, float], lat: float, lon: float, alt: float
) -> tuple[float, float, float]:
    """Inverse of :func:`ned_to_geodetic`: (north, east, down) metres from origin."""
    lat0, lon0, alt0 = origin
    north = math.radians(lat - lat0) * EARTH_RADIUS_M
    east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return north, east, alt0 - alt
