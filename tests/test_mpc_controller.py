"""FormationMPC (Eq. 5): constraint residuals for every method, errors, warm start, consensus."""

import math

import numpy as np
import pytest

from service.mpc import (
    AVOIDANCE_METHODS,
    ConfigError,
    Cylinder,
    FormationMPC,
    FormationSpec,
    Limits,
    MPCConfig,
    MPCResult,
    ObstacleError,
    Prism,
)
from service.mpc.avoidance import polyhedral

#: Input box / jerk / hold residual tolerance: the controller projects the solver's inputs, so
#: these hold to rounding.
INPUT_TOL = 1e-9
#: Speed box residual (m/s): states come from the exact model of the projected inputs, the solver
#: enforces the box to its own tolerance.
SPEED_TOL = 1e-3

SQUARE = np.array([[1.5, 1.5, 0.0], [1.5, -1.5, 0.0], [-1.5, -1.5, 0.0], [-1.5, 1.5, 0.0]])


def reference(k, t0=0.0, speed=3.0):
    ts = t0 + 0.1 * np.arange(k + 1)
    pos = np.stack([speed * ts, np.zeros_like(ts), np.full_like(ts, -10.0)], axis=1)
    return pos, np.tile([speed, 0.0, 0.0], (k + 1, 1))


def square_states(down: float | None = None, north_speed: float = 0.0) -> np.ndarray:
    """States (4, 6) of the fleet on SQUARE (at NED down ``down`` when given), moving north at
    ``north_speed``."""
    x = np.zeros((4, 6))
    x[:, :3] = SQUARE
    if down is not None:
        x[:, 2] = down
    x[:, 3] = north_speed
    return x


def check_residuals(res: MPCResult, cfg: MPCConfig, u_prev: np.ndarray) -> None:
    lim = cfg.limits
    step = lim.jerk_max * cfg.dt
    u, x = res.u, res.x
    k, c = cfg.horizon, cfg.control_horizon
    assert u.shape == (k, 4, 3) and x.shape == (k + 1, 4, 6)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(x))
    assert np.max(np.abs(u)) <= lim.a_max + INPUT_TOL
    assert np.max(np.abs(u[0] - u_prev)) <= step + INPUT_TOL
    assert np.max(np.abs(np.diff(u, axis=0))) <= step + INPUT_TOL
    np.testing.assert_array_equal(u[c:], np.broadcast_to(u[c - 1], u[c:].shape))
    assert np.max(np.abs(x[1:, :, 3:])) <= lim.v_max + SPEED_TOL
    dt = cfg.dt
    np.testing.assert_allclose(x[1:, :, :3], x[:-1, :, :3] + dt * x[:-1, :, 3:] + 0.5 * dt**2 * u,
                               atol=1e-9)
    np.testing.assert_allclose(x[1:, :, 3:], x[:-1, :, 3:] + dt * u, atol=1e-9)


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_planned_inputs_respect_bounds_jerk_and_hold(method):
    cfg = MPCConfig(avoidance=method, limits=Limits(a_max=3.0, v_max=4.0, jerk_max=20.0))
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    x = square_states(-10.0)
    # The previous input points the wrong way: the jerk bound against it must bind.
    u_prev = np.tile([-3.0, 2.0, 0.0], (4, 1))
    obstacles = [Cylinder("pillar", (9.0, 0.0), 1.0), Prism("box", ((12, 3), (14, 3), (14, 5)))]
    for tick in range(8):
        ref_pos, ref_vel = reference(cfg.horizon, 0.1 * tick)
        res = mpc.solve(x, u_prev, ref_pos, ref_vel, obstacles)
        assert res.success, res.status
        check_residuals(res, cfg, u_prev)
        assert res.method == method and res.solve_time_s > 0 and math.isfinite(res.cost)
        u_prev = res.first_input()
        x = res.x[1].copy()
    # The jerk bound made the first input climb from u_prev, not jump to the optimum.
    assert u_prev[0, 0] > -3.0


def test_errors_are_clear():
    with pytest.raises(ConfigError, match="control_horizon C = 21 must not exceed"):
        MPCConfig(horizon=20, control_horizon=21)
    with pytest.raises(ConfigError, match="known methods"):
        MPCConfig(avoidance="magic")
    with pytest.raises(ConfigError, match="dt"):
        MPCConfig(dt=0.0)
    with pytest.raises(ConfigError, match="p_min"):
        Limits(p_min=(0.0, 0.0, 0.0), p_max=(0.0, 1.0, 1.0))
    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((3, 3))))
    ref_pos, ref_vel = reference(20)
    with pytest.raises(ConfigError, match=r"x0 must have shape \(3, 6\)"):
        mpc.solve(np.zeros((2, 6)), np.zeros((3, 3)), ref_pos, ref_vel)
    with pytest.raises(ConfigError, match="ref_pos"):
        mpc.solve(np.zeros((3, 6)), np.zeros((3, 3)), ref_pos[:5], ref_vel)
    bad = np.zeros((3, 6))
    bad[1, 2] = np.nan
    with pytest.raises(ConfigError, match="x0 must be finite"):
        mpc.solve(bad, np.zeros((3, 3)), ref_pos, ref_vel)


def test_drone_starting_inside_an_obstacle_is_named():
    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((3, 3))))
    x0 = np.zeros((3, 6))
    x0[:, 0] = [0.0, 10.0, 20.0]
    x0[2, :2] = [20.4, 0.0]
    ref_pos, ref_vel = reference(20)
    with pytest.raises(ObstacleError) as err:
        mpc.solve(x0, np.zeros((3, 3)), ref_pos, ref_vel, [Cylinder("pillar-1", (20.0, 0.0), 0.8)])
    assert str(err.value) == "drone 2 starts inside obstacle 'pillar-1' (clearance -0.40 m)"
    x0[2, :2] = [20.0, 1.0]  # 0.2 m from the surface: within R_drone
    with pytest.raises(ObstacleError, match=r"drone 2 starts within its radius 0\.30 m"):
        mpc.solve(x0, np.zeros((3, 3)), ref_pos, ref_vel, [Cylinder("pillar-1", (20.0, 0.0), 0.8)])


def test_warm_start_argument_is_checked_and_used():
    # No time budget: a cold solve may need more than the default 50 ms, and this compares plans.
    cfg = MPCConfig(avoidance="polyhedral", time_budget_s=math.inf)
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    x = square_states()
    ref_pos, ref_vel = reference(cfg.horizon)
    first = mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    assert first.success
    mpc.reset()
    cold = mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    np.testing.assert_allclose(cold.u, first.u, atol=1e-6)  # reset forgets everything
    mpc.reset()
    warm = mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel, warm=first)
    assert warm.success
    # Warm-started from the plan it linearises (and centres its trust region) around that plan.
    assert not np.allclose(warm.u, cold.u, atol=1e-3)
    wrong = MPCResult(True, "", "polyhedral", np.zeros((5, 4, 3)), np.zeros((6, 4, 6)), 0.0,
                      0.0, 0.0, 0, 0, 0)
    with pytest.raises(ConfigError, match=r"warm\.u"):
        mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel, warm=wrong)


def test_consensus_formation_converges_to_the_relative_offsets():
    offsets = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    cfg = MPCConfig(formation="consensus", avoidance="polyhedral")
    spec = FormationSpec(offsets=offsets)
    mpc = FormationMPC(cfg, spec)
    x = np.zeros((3, 6))
    x[:, :3] = [[1.0, 1.0, -5.0], [2.0, -1.0, -5.0], [-1.0, 2.0, -4.0]]
    target = np.array([0.0, 0.0, -5.0])
    ref_pos = np.tile(target, (cfg.horizon + 1, 1))
    ref_vel = np.zeros((cfg.horizon + 1, 3))

    def rel_error(state):
        return max(np.linalg.norm((state[j, :3] - state[i, :3]) - (offsets[j] - offsets[i]))
                   for i, j in spec.edges)

    before = rel_error(x)
    u = np.zeros((3, 3))
    for _ in range(60):
        res = mpc.solve(x, u, ref_pos, ref_vel)
        assert res.success, res.status
        u = res.first_input()
        x = res.x[1].copy()
    assert rel_error(x) < 0.1 * before
    # The terminal term anchors the formation on the reference (no free drift of the centroid).
    assert np.linalg.norm(x[:, :3].mean(axis=0) - (target + offsets.mean(axis=0))) < 0.5


def test_formation_and_config_types_are_checked():
    with pytest.raises(ConfigError, match="MPCConfig"):
        FormationMPC("config", FormationSpec(offsets=np.zeros((1, 3))))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="FormationSpec"):
        FormationMPC(MPCConfig(), np.zeros((1, 3)))  # type: ignore[arg-type]


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_warm_up_builds_ahead_and_forgets_its_plan(method, monkeypatch):
    """warm_up() moves the construction out of the first tick: that tick builds nothing, and it
    plans as a fresh controller does (warm_up's plan is not used as a warm start)."""
    cfg = MPCConfig(avoidance=method, time_budget_s=math.inf)  # compares plans: no cut-off
    # Whether a QP method polishes follows its measured refactorisation time: on a loaded
    # machine one controller's first (cold) refactorisation passed the limit and it did not
    # polish while the other did, plans 0.6 m/s^2 apart (the suite under 2 workers). The
    # comparison is of the problems, so both polish.
    monkeypatch.setattr(polyhedral, "POLISH_MAX_REFACTOR_S", math.inf)
    x = square_states(-10.0, 3.0)
    ref_pos, ref_vel = reference(cfg.horizon)
    obstacles = [Cylinder("pillar", (6.0, 1.5), 0.6), Prism("box", ((5, -3), (7, -3), (6, -1)))]
    fresh = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    cold = fresh.solve(x, np.zeros((4, 3)), ref_pos, ref_vel, obstacles)
    assert cold.build_time_s > 0.0
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    ahead = mpc.warm_up(x, np.zeros((4, 3)), ref_pos, ref_vel, obstacles)
    assert ahead.build_time_s > 0.0
    first = mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel, obstacles)
    assert first.build_time_s == 0.0
    assert first.success == cold.success
    assert first.n_obstacle_terms == cold.n_obstacle_terms > 0
    assert first.n_pair_terms == cold.n_pair_terms
    # Same problem from the same start (zero duals, initial OSQP rho): the same plan, to the
    # solver's tolerance (warm_up reserves more, inactive, rows than a cold first solve needs).
    np.testing.assert_allclose(first.u, cold.u, atol=1e-3)


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_a_solve_out_of_time_returns_a_finite_plan_and_says_so(method):
    """A budget far below one solver iteration: the solver stops, and the result is a finite plan
    (its checked last iterate, the QP's plan or the fallback) with a status that says so."""
    cfg = MPCConfig(avoidance=method)
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    x = square_states(-10.0, 2.0)
    ref_pos, ref_vel = reference(cfg.horizon, speed=2.0)
    obstacles = [Cylinder("pillar", (6.0, 1.5), 0.6)]
    mpc.warm_up(x, np.zeros((4, 3)), ref_pos, ref_vel, obstacles)
    first = mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel, obstacles, budget_s=math.inf)
    assert first.success and not first.truncated
    cut = mpc.solve(x, first.u[0], ref_pos, ref_vel, obstacles, warm=first, budget_s=1e-9)
    assert cut.truncated
    assert np.all(np.isfinite(cut.u)) and np.all(np.isfinite(cut.x))
    assert any(word in cut.status for word in ("cut short", "User_Requested_Stop", "no time"))
    if cut.success:
        assert "truncated at the time budget, plan checked" in cut.status
    else:
        assert "fallback" in cut.status


def test_time_budget_is_validated_and_defaults_from_dt():
    assert MPCConfig(dt=0.1).solve_budget_s == pytest.approx(0.05)
    assert MPCConfig(dt=0.1, time_budget_s=0.02).solve_budget_s == 0.02
    assert MPCConfig(time_budget_s=math.inf).solve_budget_s == math.inf
    for bad in (0.0, -1.0, math.nan, "fast", True):
        with pytest.raises(ConfigError, match=r"MPCConfig\.time_budget_s"):
            MPCConfig(time_budget_s=bad)  # type: ignore[arg-type]
    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=SQUARE))
    x = square_states()
    ref_pos, ref_vel = reference(20)
    with pytest.raises(ConfigError, match="budget_s"):
        mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel, budget_s=0.0)
    with pytest.raises(ConfigError, match="obstacle_slots"):
        mpc.warm_up(x, np.zeros((4, 3)), ref_pos, ref_vel, obstacle_slots=-1)


def test_set_formation_swaps_offsets_without_a_rebuild():
    cfg = MPCConfig(avoidance="polyhedral", time_budget_s=math.inf)
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    x = square_states()
    ref_pos, ref_vel = reference(cfg.horizon)
    mpc.warm_up(x, np.zeros((4, 3)), ref_pos, ref_vel)
    builds = mpc.builds
    wide = FormationSpec(offsets=2.0 * SQUARE)
    mpc.set_formation(wide)
    res = mpc.solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    fresh = FormationMPC(cfg, wide).solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    assert mpc.builds == builds
    assert res.success and fresh.success
    np.testing.assert_allclose(res.x[-1, :, :3], fresh.x[-1, :, :3], atol=1e-2)
    with pytest.raises(ConfigError, match="same drone count"):
        mpc.set_formation(FormationSpec(offsets=SQUARE[:3]))


def _fly_by_obstacles(method: str, shift: np.ndarray, ticks: int = 30) -> list[MPCResult]:
    """The square flying past a pillar and a prism under a finite position box, ``shift`` (3,)
    from the fleet frame's origin: ``ticks`` solves of a closed loop on the plan's own states."""
    sx, sy, sz = shift
    cfg = MPCConfig(avoidance=method,
                    limits=Limits(p_min=(sx - 50.0, sy - 50.0, sz - 30.0),
                                  p_max=(sx + 50.0, sy + 50.0, sz - 8.5)))
    mpc = FormationMPC(cfg, FormationSpec(offsets=SQUARE))
    obstacles = [Cylinder("pillar", (sx + 4.0, sy + 1.2), 0.5),
                 Prism("block", ((sx + 8.0, sy - 3.0), (sx + 9.0, sy - 3.0), (sx + 9.0, sy - 1.8),
                                 (sx + 8.0, sy - 1.8)), z_min=sz - 15.0, z_max=sz - 5.0)]
    x0 = square_states(down=-10.0, north_speed=2.0)
    x0[:, :3] += shift
    u_prev = np.zeros((4, 3))
    out = []
    for t in range(ticks):
        ref, vel = reference(cfg.horizon, t0=0.1 * t, speed=2.0)
        res = mpc.solve(x0, u_prev, ref + shift, vel, obstacles, budget_s=math.inf)
        out.append(res)
        x0, u_prev = res.x[1], res.u[0]
    return out


@pytest.mark.parametrize("method", ["polyhedral", "penalty-linear", "log-barrier"])
def test_a_fleet_far_from_the_frame_origin_flies_the_plan_it_would_fly_at_it(method):
    """The solve is posed in a frame centred on the fleet: 2 km from the fleet frame's origin the
    same flight gives the same plans (in the fleet frame) as at the origin, every solve as good.
    Posed in the fleet frame, the solvers' relative tolerances (OSQP: eps_rel |A z|) grew with
    the distance: polyhedral failed 22 of these 30 solves on avoidance slack it did not need,
    penalty-linear 11, log-barrier 4."""
    shift = np.array([1500.0, -1300.0, -20.0])
    near = _fly_by_obstacles(method, np.zeros(3))
    far = _fly_by_obstacles(method, shift)
    assert all(r.success for r in near), [r.status for r in near if not r.success]
    assert all(r.success for r in far), [r.status for r in far if not r.success]
    for a, b in zip(near, far, strict=True):
        np.testing.assert_allclose(b.u, a.u, atol=2e-2)
        np.testing.assert_allclose(b.x[..., :3] - shift, a.x[..., :3], atol=1e-2)
        assert b.min_clearance_m == pytest.approx(a.min_clearance_m, abs=1e-2)
