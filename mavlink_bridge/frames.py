"""Geodetic (WGS-84 lat/lon/alt) <-> fleet NED around a fleet origin.

The horizontal axes are those of the local tangent plane at the origin: a point is taken at the
origin's altitude on the WGS-84 ellipsoid, converted to ECEF, and its offset from the origin is
rotated into north/east. That is exact for the plane (no flat-earth scaling error: the naive
``dlon * R * cos(lat0)`` form errs by ``east * north * tan(lat) / R``, ~17 cm for a 1 km x 1 km
offset at 47 deg). Vertical is the altitude difference, ``z = -(alt - alt0)``, not the distance
below the plane, so a vehicle flying level 3 km away still reads its real altitude (the plane
itself drops 0.7 m below the earth's surface there). Horizontal distances on the plane differ
from geodesic ones by the plane's projection error, under 1 mm at 3 km.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

_A = 6378137.0                    # WGS-84 semi-major axis, m
_F = 1.0 / 298.257223563          # WGS-84 flattening
_E2 = _F * (2.0 - _F)             # first eccentricity squared


@dataclass(frozen=True)
class LocalTangentPlane:
    """Fleet NED frame around ``origin`` = (lat deg, lon deg, alt AMSL m)."""

    lat0: float
    lon0: float
    alt0: float
    _ecef0: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    _trig: tuple[float, float, float, float] = field(init=False, repr=False, compare=False)
    _scale: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat0 < 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"origin ({self.lat0}, {self.lon0}) is not a valid latitude/longitude")
        if not math.isfinite(self.alt0):
            raise ValueError(f"origin altitude {self.alt0} is not finite")
        # Frozen dataclass: derived constants are set once here, not on every conversion.
        phi, lam = math.radians(self.lat0), math.radians(self.lon0)
        object.__setattr__(self, "_trig", (math.sin(phi), math.cos(phi), math.sin(lam),
                                           math.cos(lam)))
        object.__setattr__(self, "_ecef0", self._ecef(self.lat0, self.lon0))
        s = math.sin(phi)
        w = 1.0 - _E2 * s * s
        # Metres per radian of latitude / longitude at the origin (for the inverse's iteration).
        object.__setattr__(self, "_scale", (_A * (1.0 - _E2) / (w * math.sqrt(w)) + self.alt0,
                                            (_A / math.sqrt(w) + self.alt0) * math.cos(phi)))

    @classmethod
    def from_origin(cls, origin: tuple[float, float, float]) -> LocalTangentPlane:
        return cls(float(origin[0]), float(origin[1]), float(origin[2]))

    @property
    def origin(self) -> tuple[float, float, float]:
        return (self.lat0, self.lon0, self.alt0)

    def _ecef(self, lat: float, lon: float) -> tuple[float, float, float]:
        phi, lam = math.radians(lat), math.radians(lon)
        sp, cp = math.sin(phi), math.cos(phi)
        n = _A / math.sqrt(1.0 - _E2 * sp * sp)
        h = self.alt0
        return ((n + h) * cp * math.cos(lam), (n + h) * cp * math.sin(lam),
                (n * (1.0 - _E2) + h) * sp)

    def to_ned(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """Geodetic (deg, deg, m AMSL) -> fleet NED (m)."""
        x, y, z = self._ecef(lat, lon)
        x0, y0, z0 = self._ecef0
        dx, dy, dz = x - x0, y - y0, z - z0
        sp, cp, sl, cl = self._trig
        north = -sp * cl * dx - sp * sl * dy + cp * dz
        east = -sl * dx + cl * dy
        return (north, east, -(alt - self.alt0))

    def to_geodetic(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """Fleet NED (m) -> geodetic (deg, deg, m AMSL); inverts :meth:`to_ned` (Newton, < 1 µm)."""
        r_n, r_e = self._scale
        lat = self.lat0 + math.degrees(north / r_n)
        lon = self.lon0 + math.degrees(east / r_e)
        for _ in range(4):
            n, e, _d = self.to_ned(lat, lon, self.alt0)
            lat += math.degrees((north - n) / r_n)
            lon += math.degrees((east - e) / r_e)
        return (lat, (lon + 180.0) % 360.0 - 180.0, self.alt0 - down)
