"""sim_sitl_stub.dynamics: the point mass against the analytic first-order-lag solution."""

import math

import pytest

from sim_sitl_stub.dynamics import (
    WIND_DRAG_PER_S,
    DynamicsParams,
    PointMass,
    PositionNoise,
    lag_response,
)

TAU = 0.15


def airborne(params: DynamicsParams) -> PointMass:
    return PointMass(params, position=(0.0, 0.0, -50.0))


@pytest.mark.parametrize("hz", [100.0, 200.0, 1000.0])
def test_constant_command_matches_analytic_lag_solution(hz: float) -> None:
    # Exact zero-order-hold integration: the discrete state equals the analytic one to rounding
    # (tolerance 1e-9 m) at any physics rate.
    pm = airborne(DynamicsParams(tau_s=TAU, dt=1.0 / hz))
    command = (1.0, -0.5, 0.25)
    pm.run(command, 2.0)
    for axis, c in enumerate(command):
        p, v, a = lag_response(c, 2.0, TAU)
        start = -50.0 if axis == 2 else 0.0
        assert pm.p[axis] - start == pytest.approx(p, abs=1e-9)
        assert pm.v[axis] == pytest.approx(v, abs=1e-9)
        assert pm.a[axis] == pytest.approx(a, abs=1e-9)


def test_lag_differs_from_an_ideal_double_integrator_by_tau() -> None:
    # After the transient the velocity trails c * t by c * tau (a pure double integrator would not).
    pm = airborne(DynamicsParams(tau_s=TAU))
    pm.run((2.0, 0.0, 0.0), 3.0)
    assert 2.0 * 3.0 - pm.v[0] == pytest.approx(2.0 * TAU, rel=1e-6)
    assert pm.a[0] == pytest.approx(2.0, abs=1e-6)


def test_acceleration_command_is_clipped_to_a_max_keeping_direction() -> None:
    pm = airborne(DynamicsParams(tau_s=TAU, a_max=2.0))
    pm.run((30.0, 40.0, 0.0), 1.5)
    assert math.hypot(pm.a[0], pm.a[1]) == pytest.approx(2.0 * (1 - math.exp(-1.5 / TAU)), 1e-6)
    assert pm.a[1] / pm.a[0] == pytest.approx(40.0 / 30.0)


def test_speed_is_limited_to_v_max() -> None:
    pm = airborne(DynamicsParams(a_max=8.0, v_max=3.0))
    pm.run((8.0, 0.0, 0.0), 2.0)
    assert math.sqrt(sum(x * x for x in pm.v)) == pytest.approx(3.0, abs=1e-9)


def test_ground_contact_stops_descent_and_sliding() -> None:
    pm = PointMass(DynamicsParams(), position=(0.0, 0.0, -1.0))
    pm.run((0.0, 0.0, 3.0), 2.0)  # commanded down through the ground
    assert pm.p[2] == 0.0
    assert pm.v[2] == 0.0
    assert pm.landed
    pm.run((2.0, 0.0, 0.0), 1.0)  # horizontal push while sitting on the ground: skids hold
    assert pm.p[0] == 0.0 and pm.v[0] == 0.0
    pm.run((0.0, 0.0, -2.0), 1.0)  # lifting off works
    assert pm.p[2] < -0.3 and not pm.on_ground


def test_start_below_ground_is_clamped() -> None:
    assert PointMass(DynamicsParams(), position=(0.0, 0.0, 2.0)).p[2] == 0.0


def test_wind_is_a_constant_disturbance_while_airborne_only() -> None:
    wind = (5.0, 0.0, 0.0)
    pm = airborne(DynamicsParams(wind_ned=wind))
    pm.run((0.0, 0.0, 0.0), 2.0)
    d = WIND_DRAG_PER_S * 5.0
    assert pm.v[0] == pytest.approx(d * 2.0, abs=1e-9)
    assert pm.p[0] == pytest.approx(d * 2.0**2 / 2.0, abs=1e-9)
    grounded = PointMass(DynamicsParams(wind_ned=wind))
    grounded.run((0.0, 0.0, 0.0), 2.0)
    assert grounded.p == [0.0, 0.0, 0.0]


def test_wind_runs_are_reproducible() -> None:
    runs = []
    for _ in range(2):
        pm = airborne(DynamicsParams(wind_ned=(1.0, -2.0, 0.5)))
        pm.run((0.3, 0.1, -0.2), 1.0)
        runs.append((tuple(pm.p), tuple(pm.v)))
    assert runs[0] == runs[1]


def test_position_noise_is_seeded_and_has_the_requested_spread() -> None:
    a = [PositionNoise(0.5, seed=7).sample() for _ in range(1)]
    b = [PositionNoise(0.5, seed=7).sample() for _ in range(1)]
    assert a == b
    noise = PositionNoise(0.5, seed=3)
    xs = [noise.sample()[0] for _ in range(4000)]
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert abs(mean) < 0.05  # 5 standard errors of the mean
    assert std == pytest.approx(0.5, rel=0.06)
    assert PositionNoise(0.5, seed=4).sample() != PositionNoise(0.5, seed=3).sample()
    assert PositionNoise(0.0, seed=3).sample() == (0.0, 0.0, 0.0)
