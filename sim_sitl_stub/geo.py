"""Conversion between a vehicle's local NED frame and WGS-84 latitude/longitude/altitude.

The horizontal axes are those of the WGS-84 local tangent plane at the origin, the same
definition ``mavlink_bridge.frames.LocalTangentPlane`` uses (this package speaks only MAVLink
and must not import the bridge, so the formula is repeated here; tests/test_stub_geo.py checks
that the two agree): a point is taken at the origin's altitude on the ellipsoid, converted to
ECEF, and its offset from the origin rotated into north/east; down is the altitude difference.
A spherical flat-earth form would disagree with a GCS by the ellipsoid's radius of curvature
(0.1-0.2 %, 5 m east read as 5.0095 m at 47 deg).
"""

from __future__ import annotations

import math
from functools import lru_cache

A = 6378137.0  # WGS-84 semi-major axis, m
F = 1.0 / 298.257223563  # WGS-84 flattening
E2 = F * (2.0 - F)  # first eccentricity squared
INVERSE_ITERATIONS = 4


class TangentPlane:
    """NED metres about ``origin`` = (lat deg, lon deg, alt AMSL m) on the WGS-84 tangent plane."""

    __slots__ = ("_ecef0", "_scale", "_trig", "alt0", "lat0", "lon0")

    def __init__(self, origin: tuple[float, float, float]) -> None:
        self.lat0, self.lon0, self.alt0 = (float(c) for c in origin)
        phi, lam = math.radians(self.lat0), math.radians(self.lon0)
        self._trig = (math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam))
        self._ecef0 = self._ecef(self.lat0, self.lon0)
        s = math.sin(phi)
        w = 1.0 - E2 * s * s
        # Metres per radian of latitude / longitude at the origin: the inverse's first guess.
        self._scale = (
            A * (1.0 - E2) / (w * math.sqrt(w)) + self.alt0,
            (A / math.sqrt(w) + self.alt0) * math.cos(phi),
        )

    def _ecef(self, lat: float, lon: float) -> tuple[float, float, float]:
        phi, lam = math.radians(lat), math.radians(lon)
        sp, cp = math.sin(phi), math.cos(phi)
        n = A / math.sqrt(1.0 - E2 * sp * sp)
        h = self.alt0
        return (
            (n + h) * cp * math.cos(lam),
            (n + h) * cp * math.sin(lam),
            (n * (1.0 - E2) + h) * sp,
        )

    def to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        x, y, z = self._ecef(lat, lon)
        x0, y0, z0 = self._ecef0
        dx, dy, dz = x - x0, y - y0, z - z0
        sp, cp, sl, cl = self._trig
        north = -sp * cl * dx - sp * sl * dy + cp * dz
        east = -sl * dx + cl * dy
        return north, east, self.alt0 - alt

    def to_geodetic(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        r_n, r_e = self._scale
        lat = self.lat0 + math.degrees(north / r_n)
        lon = self.lon0 + math.degrees(east / r_e)
        for _ in range(INVERSE_ITERATIONS):  # Newton on the plane: < 1 µm after 4 steps
            n, e, _d = self.to_ned(lat, lon, self.alt0)
            lat += math.degrees((north - n) / r_n)
            lon += math.degrees((east - e) / r_e)
        return lat, (lon + 180.0) % 360.0 - 180.0, self.alt0 - down


@lru_cache(maxsize=1024)
def plane_at(origin: tuple[float, float, float]) -> TangentPlane:
    """The (cached) tangent plane of an origin: vehicles convert about their own home."""
    return TangentPlane(origin)


def ned_to_geodetic(
    origin: tuple[float, float, float], north: float, east: float, down: float
) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt AMSL m) of the point ``(north, east, down)`` metres from origin."""
    return plane_at(tuple(origin)).to_geodetic(north, east, down)  # type: ignore[arg-type]


def geodetic_to_ned(
    origin: tuple[float, float, float], lat: float, lon: float, alt: float
) -> tuple[float, float, float]:
    """Inverse of :func:`ned_to_geodetic`: (north, east, down) metres from origin."""
    return plane_at(tuple(origin)).to_ned(lat, lon, alt)  # type: ignore[arg-type]
