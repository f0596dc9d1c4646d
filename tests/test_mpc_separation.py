"""The per-tick pair separation (service.mpc.separation): grown by the two drones' position
uncertainty, kept by the QP and the NLP methods, and a parameter of the built problem (no
rebuild when it changes)."""

import numpy as np
import pytest

from service.mpc import ConfigError, FormationMPC, FormationSpec, MPCConfig
from service.mpc.config import AvoidanceParams
from service.mpc.separation import (
    PAIR_GROW_MAX_M,
    checked_pair_grow,
    pair_growth,
    pair_separation,
)

#: Slots 0.6 m apart, less than 2 r_drone + margin (0.8 m): the pair constraint decides how
#: close the two drones come.
OFFSETS = np.array([[0.0, -0.3, 0.0], [0.0, 0.3, 0.0]])
K = 10


def test_pair_separation_sums_both_drones_and_caps_the_sum() -> None:
    ap = AvoidanceParams(r_drone=0.3, margin=0.2)
    grow = np.array([0.1, 0.05, 0.3, 0.3])
    pi, pj = np.array([0, 0, 2]), np.array([1, 2, 3])
    np.testing.assert_allclose(pair_growth(grow, pi, pj), [0.15, 0.4, PAIR_GROW_MAX_M])
    np.testing.assert_allclose(pair_separation(ap, grow, pi, pj),
                               0.8 + np.array([0.15, 0.4, PAIR_GROW_MAX_M]))
    np.testing.assert_allclose(pair_separation(ap, np.zeros(0), pi, pj), [0.8] * 3)


def test_checked_pair_grow_names_what_is_wrong() -> None:
    np.testing.assert_array_equal(checked_pair_grow(None, 3), np.zeros(3))
    with pytest.raises(ConfigError, match=r"pair_grow must have shape \(2,\)"):
        checked_pair_grow(np.zeros(3), 2)
    with pytest.raises(ConfigError, match="finite and >= 0"):
        checked_pair_grow(np.array([0.1, -0.1]), 2)
    with pytest.raises(ConfigError, match="finite and >= 0"):
        checked_pair_grow(np.array([0.1, np.nan]), 2)


def fly_together(method: str, grow: np.ndarray | None, ticks: int) -> tuple[float, FormationMPC]:
    """Two drones 2 m apart pulled toward slots 0.6 m apart, in closed loop on the exact model;
    the closest they come (centre distance)."""
    cfg = MPCConfig(horizon=K, control_horizon=5, avoidance=method)
    mpc = FormationMPC(cfg, FormationSpec(offsets=OFFSETS))
    x = np.zeros((2, 6))
    x[:, 1] = [-1.0, 1.0]
    x[:, 2] = -10.0
    ref_pos = np.tile([0.0, 0.0, -10.0], (K + 1, 1))
    ref_vel = np.zeros((K + 1, 3))
    u = np.zeros((2, 3))
    mpc.warm_up(x, u, ref_pos, ref_vel)
    closest = np.inf
    for _ in range(ticks):
        res = mpc.solve(x, u, ref_pos, ref_vel, pair_grow=grow)
        assert res.success, res.status
        x, u = res.x[1], res.u[0]
        closest = min(closest, float(np.linalg.norm(x[0, :3] - x[1, :3])))
    return closest, mpc


@pytest.mark.parametrize("method", ["polyhedral", "explicit"])
def test_the_separation_grows_by_the_pair_uncertainty_without_a_rebuild(method: str) -> None:
    plain, _ = fly_together(method, None, 25)
    assert 0.8 - 0.02 <= plain < 0.9, plain                   # the constraint binds at 0.8 m
    grow = np.array([0.15, 0.05])
    grown, mpc = fly_together(method, grow, 25)
    assert grown >= 0.8 + 0.2 - 0.02, grown                   # 2 r_drone + margin + 0.15 + 0.05
    # One problem, built at warm-up, for every growth: the next ticks change only parameters.
    builds, solver = mpc.builds, mpc.method._solver
    x = np.zeros((2, 6))
    x[:, 1] = [-1.0, 1.0]
    x[:, 2] = -10.0
    ref_pos = np.tile([0.0, 0.0, -10.0], (K + 1, 1))
    for g in (np.zeros(2), np.array([0.3, 0.3]), np.array([0.05, 0.0])):
        res = mpc.solve(x, np.zeros((2, 3)), ref_pos, np.zeros((K + 1, 3)), pair_grow=g)
        assert res.success, res.status
    assert mpc.builds == builds and mpc.method._solver is solver


def test_a_growth_of_the_wrong_shape_is_refused() -> None:
    mpc = FormationMPC(MPCConfig(horizon=K, control_horizon=5), FormationSpec(offsets=OFFSETS))
    x = np.zeros((2, 6))
    x[:, 1] = [-1.0, 1.0]
    with pytest.raises(ConfigError, match="pair_grow"):
        mpc.solve(x, np.zeros((2, 3)), np.zeros((K + 1, 3)), np.zeros((K + 1, 3)),
                  pair_grow=np.zeros(3))


def test_the_log_barrier_pushes_the_pair_apart_by_its_growth_without_a_rebuild() -> None:
    """A barrier, not a constraint: the pair settles where the barrier balances the tracking
    cost, farther out when the separation it is measured from grows."""
    plain, _ = fly_together("log-barrier", None, 25)
    grown, mpc = fly_together("log-barrier", np.array([0.15, 0.05]), 25)
    assert grown > plain + 0.05 and grown > 1.0, (plain, grown)
    builds = mpc.builds
    x = np.zeros((2, 6))
    x[:, 1] = [-1.0, 1.0]
    x[:, 2] = -10.0
    for g in (np.zeros(2), np.array([0.2, 0.2])):
        mpc.solve(x, np.zeros((2, 3)), np.tile([0.0, 0.0, -10.0], (K + 1, 1)),
                  np.zeros((K + 1, 3)), pair_grow=g)
    assert mpc.builds == builds
