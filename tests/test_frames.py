"""Geodetic <-> fleet NED: accuracy of the local tangent plane against a geodesic reference."""

import math

import pytest

from mavlink_bridge import LocalTangentPlane


def _geodesic_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Vincenty inverse on WGS-84 (reference distance)."""
    a, f = 6378137.0, 1 / 298.257223563
    b = a * (1 - f)
    L = math.radians(lon2 - lon1)
    U1 = math.atan((1 - f) * math.tan(math.radians(lat1)))
    U2 = math.atan((1 - f) * math.tan(math.radians(lat2)))
    lam = L
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        ss = math.hypot(math.cos(U2) * sl, math.cos(U1) * math.sin(U2)
                        - math.sin(U1) * math.cos(U2) * cl)
        cs = math.sin(U1) * math.sin(U2) + math.cos(U1) * math.cos(U2) * cl
        sigma = math.atan2(ss, cs)
        sa = math.cos(U1) * math.cos(U2) * sl / ss
        c2a = 1 - sa * sa
        c2sm = cs - 2 * math.sin(U1) * math.sin(U2) / c2a
        C = f / 16 * c2a * (4 + f * (4 - 3 * c2a))
        prev = lam
        lam = L + (1 - C) * f * sa * (sigma + C * ss * (c2sm + C * cs * (-1 + 2 * c2sm ** 2)))
        if abs(lam - prev) < 1e-13:
            break
    u2 = c2a * (a * a - b * b) / (b * b)
    A = 1 + u2 / 16384 * (4096 + u2 * (-768 + u2 * (320 - 175 * u2)))
    B = u2 / 1024 * (256 + u2 * (-128 + u2 * (74 - 47 * u2)))
    ds = B * ss * (c2sm + B / 4 * (cs * (-1 + 2 * c2sm ** 2)
                                   - B / 6 * c2sm * (-3 + 4 * ss ** 2) * (-3 + 4 * c2sm ** 2)))
    return b * A * (sigma - ds)


@pytest.mark.parametrize("origin", [(47.397742, 8.545594, 488.0),
                                    (-35.363261, 149.165230, 584.0), (64.1, -21.9, 10.0)])
def test_round_trip_and_accuracy(origin: tuple[float, float, float]) -> None:
    plane = LocalTangentPlane.from_origin(origin)
    offsets = [(1000.0, 0.0), (0.0, 1000.0), (700.0, -700.0), (-2000.0, 1500.0), (3000.0, 3000.0)]
    for north, east in offsets:
        lat, lon, alt = plane.to_geodetic(north, east, -30.0)
        assert alt == pytest.approx(origin[2] + 30.0)
        back = plane.to_ned(lat, lon, alt)
        assert back == pytest.approx((north, east, -30.0), abs=1e-6)
        # Plane distance vs the ellipsoid geodesic, scaled from the ellipsoid surface up to the
        # origin altitude: within 1 cm at up to 2.5 km (the module docstring claims < 1 mm on
        # the plane; the altitude scaling with a mean radius adds up to a few mm here).
        d = _geodesic_m(origin[0], origin[1], lat, lon) * (1 + origin[2] / 6371000.0)
        assert math.hypot(north, east) == pytest.approx(d, abs=0.01)


def test_small_offsets_are_metres() -> None:
    plane = LocalTangentPlane(47.0, 8.0, 500.0)
    n, e, d = plane.to_ned(47.0 + 1e-5, 8.0 + 1e-5, 499.0)
    assert n == pytest.approx(1.1119, abs=2e-3)   # 1e-5 deg latitude ~ 1.11 m
    assert e == pytest.approx(0.7606, abs=2e-3)   # prime-vertical radius x cos(47 deg)
    assert d == pytest.approx(1.0)


def test_bad_origin() -> None:
    with pytest.raises(ValueError, match="latitude"):
        LocalTangentPlane(95.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="altitude"):
        LocalTangentPlane(0.0, 0.0, math.nan)
