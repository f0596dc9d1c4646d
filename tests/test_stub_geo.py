"""sim_sitl_stub.geo against mavlink_bridge.frames: the stub and the GCS share one projection."""

import math

import pytest

from mavlink_bridge.frames import LocalTangentPlane
from sim_sitl_stub.geo import geodetic_to_ned, ned_to_geodetic

ORIGINS = [(47.397742, 8.545594, 488.0), (-33.86, 151.21, 12.0), (64.1, -21.9, 0.0)]
OFFSETS = [(0.0, 5.0, 0.0), (5.0, 0.0, -3.0), (120.0, -35.0, -7.5), (-900.0, 1400.0, -60.0)]


@pytest.mark.parametrize("origin", ORIGINS)
@pytest.mark.parametrize("ned", OFFSETS)
def test_stub_geodetic_reads_back_in_the_bridge_frame_to_1e6_relative(
    origin: tuple[float, float, float], ned: tuple[float, float, float]
) -> None:
    lat, lon, alt = ned_to_geodetic(origin, *ned)
    back = LocalTangentPlane.from_origin(origin).to_ned(lat, lon, alt)
    scale = math.hypot(*ned)
    for got, want in zip(back, ned, strict=True):
        assert abs(got - want) <= 1e-6 * scale


@pytest.mark.parametrize("origin", ORIGINS)
def test_bridge_geodetic_reads_back_in_the_stub_frame(origin: tuple[float, float, float]) -> None:
    plane = LocalTangentPlane.from_origin(origin)
    for ned in OFFSETS:
        lat, lon, alt = plane.to_geodetic(*ned)
        assert ned_to_geodetic(origin, *ned) == pytest.approx((lat, lon, alt), abs=1e-11)
        assert geodetic_to_ned(origin, lat, lon, alt) == pytest.approx(ned, abs=1e-6)


def test_five_metres_east_reads_five_metres() -> None:
    origin = ORIGINS[0]
    lat, lon, alt = ned_to_geodetic(origin, 0.0, 5.0, 0.0)
    # The rounding of GLOBAL_POSITION_INT (1e-7 deg, ~7.5 mm east here) is all that remains.
    lat_i, lon_i = round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7
    east = LocalTangentPlane.from_origin(origin).to_ned(lat_i, lon_i, alt)[1]
    assert east == pytest.approx(5.0, abs=0.008)
