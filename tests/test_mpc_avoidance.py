"""Each avoidance method in short closed loops with the exact model, sampled between ticks."""

import dataclasses
import math

import numpy as np
import pytest

from service.mpc import (
    AVOIDANCE_METHODS,
    AvoidanceParams,
    ConfigError,
    Cylinder,
    FormationMPC,
    FormationSpec,
    MPCConfig,
    Prism,
    at_time,
    clearance,
    get_method,
)
from service.mpc.avoidance import polyhedral
from service.mpc.avoidance.base import AvoidanceMethod
from service.mpc.avoidance.penalty_linear import closest_approach
from service.mpc.avoidance.polyhedral import PolyhedralAvoidance
from service.mpc.avoidance.registry import register, registered

SUBSTEPS = 20  # plant samples per tick (exact under the piecewise-constant input)
R_DRONE = AvoidanceParams().r_drone


def closed_loop(method, obstacles, x0, targets=None, ref_vel=(2.0, 0.0, 0.0), ticks=50,
                params=None):
    """Fly ``ticks`` ticks; returns (plant samples (T, N, 3) with times, results).

    With ``targets`` (N, 3) the reference rests at the origin and the drones hold those offsets;
    otherwise a single drone follows a reference starting at its position with ``ref_vel``.
    """
    n = x0.shape[0]
    cfg = MPCConfig(avoidance=method, avoidance_params=params or AvoidanceParams())
    offsets = np.zeros((n, 3)) if targets is None else np.asarray(targets, dtype=float)
    mpc = FormationMPC(cfg, FormationSpec(offsets=offsets))
    k, dt = cfg.horizon, cfg.dt
    vel = np.zeros(3) if targets is not None else np.asarray(ref_vel, dtype=float)
    origin = np.zeros(3) if targets is not None else x0[0, :3].copy()
    x, u = x0.astype(float).copy(), np.zeros((n, 3))
    samples, times, results = [x[:, :3].copy()], [0.0], []
    for tick in range(ticks):
        ts = (tick + np.arange(k + 1)) * dt
        res = mpc.solve(x, u, origin + ts[:, None] * vel, np.tile(vel, (k + 1, 1)),
                        [at_time(o, tick * dt) for o in obstacles])
        assert np.all(np.isfinite(res.u)) and np.all(np.isfinite(res.x))
        results.append(res)
        u = res.first_input()
        h = dt / SUBSTEPS
        for sub in range(SUBSTEPS):
            x[:, :3] += h * x[:, 3:] + 0.5 * h * h * u
            x[:, 3:] += h * u
            samples.append(x[:, :3].copy())
            times.append(tick * dt + (sub + 1) * h)
    return np.array(samples), np.array(times), results


def min_clearance(obstacle, samples, times):
    pairs = zip(samples, times, strict=True)
    return min(float(np.min(clearance(at_time(obstacle, t), p))) for p, t in pairs)


def start(y=0.2):
    return np.array([[0.0, y, -5.0, 2.0, 0.0, 0.0]])


OBSTACLES = {
    "cylinder": Cylinder("pillar", (6.0, 0.0), 1.0),
    # A diamond: heading straight at its front vertex.
    "prism": Prism("block", ((5.0, 0.0), (6.2, -1.2), (7.4, 0.0), (6.2, 1.2))),
}


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
@pytest.mark.parametrize("shape", sorted(OBSTACLES))
def test_drone_goes_around_a_static_obstacle(method, shape):
    obstacle = OBSTACLES[shape]
    samples, times, results = closed_loop(method, [obstacle], start())
    assert min_clearance(obstacle, samples, times) - R_DRONE >= 0.0
    assert samples[-1, 0, 0] > 8.0, "did not get past the obstacle"
    assert sum(r.success for r in results) >= len(results) - 3
    assert max(r.n_obstacle_terms for r in results) >= 1


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_moving_obstacle_crossing_the_path_is_avoided(method):
    # Crosses the drone's straight path (x = 6 at t = 3 s) from the south at 2 m/s.
    obstacle = Cylinder("walker", (6.0, -6.0), 0.8, velocity=(0.0, 2.0))
    params = AvoidanceParams(l_danger=8.0) if method == "penalty-linear" else AvoidanceParams()
    samples, times, results = closed_loop(method, [obstacle], start(), ticks=60, params=params)
    assert min_clearance(obstacle, samples, times) - R_DRONE >= 0.0
    assert max(r.n_obstacle_terms for r in results) >= 1


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_two_drones_head_on_keep_two_radii_apart(method):
    x0 = np.array([[0.0, 0.1, -5.0, 0.0, 0.0, 0.0], [12.0, -0.1, -5.0, 0.0, 0.0, 0.0]])
    targets = np.array([[12.0, 0.1, -5.0], [0.0, -0.1, -5.0]])
    samples, _, results = closed_loop(method, [], x0, targets=targets, ticks=60)
    separation = np.linalg.norm(samples[:, 0] - samples[:, 1], axis=1)
    assert np.min(separation) >= 2.0 * R_DRONE
    assert max(r.n_pair_terms for r in results) >= 1
    # They swapped sides (went around each other rather than stopping).
    assert samples[-1, 0, 0] > 9.0 and samples[-1, 1, 0] < 3.0


@pytest.mark.parametrize("method", AVOIDANCE_METHODS)
def test_obstacles_beyond_sensing_range_do_not_enter_the_problem(method):
    obstacle = Cylinder("ahead", (4.5, 0.0), 1.0)
    x0 = start(0.0)
    ref = np.tile([0.0, 0.0, -5.0], (21, 1)) + 0.2 * np.arange(21)[:, None] * [1, 0, 0]
    vel = np.tile([2.0, 0.0, 0.0], (21, 1))
    counts = {}
    for rng in (3.0, 15.0):
        cfg = MPCConfig(avoidance=method, avoidance_params=AvoidanceParams(sensing_range=rng))
        mpc = FormationMPC(cfg, FormationSpec(offsets=np.zeros((1, 3))))
        counts[rng] = mpc.solve(x0, np.zeros((1, 3)), ref, vel, [obstacle]).n_obstacle_terms
    assert counts[3.0] == 0  # 3.5 m to the surface: unknown to the drone
    assert counts[15.0] >= 1


def test_registry():
    for name in AVOIDANCE_METHODS:
        cls = get_method(name)
        assert issubclass(cls, AvoidanceMethod) and cls.name == name
    with pytest.raises(ConfigError, match="known methods: explicit, penalty-linear"):
        get_method("potential-field")
    with pytest.raises(ConfigError, match="avoidance"):
        MPCConfig(avoidance="potential-field")
    # Every name a config accepts has registered itself (by decorator), and only those.
    assert sorted(registered()) == sorted(AVOIDANCE_METHODS)


def test_registry_refuses_a_method_under_an_unknown_or_taken_name():
    class Stray(AvoidanceMethod):
        name = "potential-field"

        def solve(self, tick):
            raise AssertionError("never solved")

    with pytest.raises(TypeError, match="potential-field"):
        register(Stray)

    class Second(Stray):
        name = "polyhedral"

    with pytest.raises(TypeError, match="two avoidance methods named 'polyhedral'"):
        register(Second)
    assert get_method("polyhedral").__name__ == "PolyhedralAvoidance"


@pytest.mark.parametrize("method", ["explicit", "log-barrier"])
def test_nlp_solvers_are_silent(method, capfd):
    """No IPOPT banner, no CasADi evaluation warnings (the barrier meets NaN by design)."""
    closed_loop(method, [OBSTACLES["cylinder"]], start(), ticks=25)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_barrier_initial_guess_is_repaired_when_an_obstacle_appears_on_the_plan():
    cfg = MPCConfig(avoidance="log-barrier")
    mpc = FormationMPC(cfg, FormationSpec(offsets=np.zeros((1, 3))))
    x0 = np.array([[0.0, 0.0, -5.0, 4.0, 0.0, 0.0]])
    ref = x0[0, :3] + 0.4 * np.arange(21)[:, None] * np.array([1.0, 0.0, 0.0])
    vel = np.tile([4.0, 0.0, 0.0], (21, 1))
    # No time budget: this is about the repair, not the clock (a loaded machine cut it short).
    first = mpc.solve(x0, np.zeros((1, 3)), ref, vel, budget_s=math.inf)
    assert first.success
    # A pillar pops up on the straight-line plan.
    pillar = Cylinder("popup", (3.6, 0.1), 0.3)
    assert np.min(clearance(pillar, first.x[:, 0, :3])) < 0
    res = mpc.solve(first.x[1], first.first_input(), ref + 0.4 * np.array([1.0, 0, 0]), vel,
                    [pillar], budget_s=math.inf)
    assert res.success, res.status
    assert res.min_clearance_m > 0.0


class SlowRefactor(PolyhedralAvoidance):
    """A QP whose KKT refactorisation would take 1000 s: no budget ever has the time for one."""

    def refactor_s(self):
        return 1e3


def slow_refactor_mpc():
    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((1, 3))))
    mpc.method = SlowRefactor(mpc.problem)
    return mpc


def solve_near_pillar(mpc, p, v, budget_s):
    pillar = Cylinder("pillar", (0.0, 0.0), 1.0)
    x0 = np.array([[*p, -5.0, *v, 0.0]])
    ref = np.tile([8.0, 1.6, -5.0], (21, 1))
    return mpc.solve(x0, np.zeros((1, 3)), ref, np.zeros((21, 3)), [pillar], budget_s=budget_s)


def test_a_qp_without_the_time_to_refactor_keeps_its_half_space_normals():
    """New normals need a refactorisation that no time limit interrupts: with less time left
    than it takes, the rows keep last tick's normals (still a valid separation) and A stays."""
    mpc = slow_refactor_mpc()
    first = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=math.inf)
    assert first.success, first.status
    refactorisations = mpc.method.refactorisations
    assert refactorisations >= 1                       # the first tick sent its normals
    # A quarter turn around the pillar: every fresh normal is ~90 degrees from the kept one.
    second = solve_near_pillar(mpc, (1.45, -1.0), (0.0, 1.0), budget_s=60.0)
    assert "last tick's normals kept" in second.status
    assert mpc.method.refactorisations == refactorisations   # A was not sent again
    assert np.all(np.isfinite(second.u)) and np.all(np.isfinite(second.x))
    if second.success:
        assert second.min_clearance_m > 0.0


def test_the_rows_of_a_fresh_qp_are_separations_a_tick_short_of_time_may_keep():
    """Never-written rows hold the build's +x normal, a unit vector: with its support offset a
    valid (if poor) separation, so even the first tick keeps A when it has no time to refactor.
    Its plan is checked like any other (here the drone is west of the pillar: no plan passes
    x >= R + R_drone + margin, and the fallback flies)."""
    mpc = slow_refactor_mpc()
    out = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=60.0)
    assert "last tick's normals kept" in out.status
    assert mpc.method.builds == 1 and mpc.method.refactorisations == 0
    assert np.all(np.isfinite(out.u)) and np.all(np.isfinite(out.x))
    assert out.success or "fallback" in out.status


def test_closest_approach_is_the_smallest_clearance_along_each_velocity_ray():
    """Eq. 13 for several drones at once, against the clearance sampled densely along each ray
    (relative to the obstacle's own motion); a drone at rest relative to it keeps its distance."""
    pillar = Cylinder("pillar", (5.0, 0.0), 1.0, velocity=(0.0, 0.5))
    p = np.array([[0.0, 0.0, -5.0], [0.0, 3.0, -5.0], [8.0, 0.0, -5.0], [0.0, -2.0, -5.0]])
    v = np.array([[2.0, 0.0, 0.0], [2.0, 0.5, 0.0], [2.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    got = closest_approach(pillar, p, v, horizon_s=2.0)
    ts = np.linspace(0.0, 20.0, 20001)
    for i in range(len(p)):
        rel = v[i, :2] - np.array(pillar.velocity)
        ray = np.zeros((len(ts), 3))
        ray[:, :2] = p[i, :2] + ts[:, None] * rel
        assert got[i] == pytest.approx(float(np.min(clearance(pillar, ray))), abs=2e-3)
    assert got[2] == pytest.approx(2.0)  # moving away: the distance now
    assert got[3] == pytest.approx(np.hypot(5.0, 2.0) - 1.0)  # at rest relative to it


def test_the_linear_penalty_counts_an_approach_only_within_the_prediction_horizon():
    """A pair's predicted approach is over the horizon (paper Sec. II-D): two formation
    neighbours 2.5 m apart drifting together at 2 cm/s (closing in about a minute) are not in
    danger; the same pair closing at 1.5 m/s within the horizon is."""
    from service.mpc.avoidance.penalty_linear import LinearPenaltyAvoidance

    offsets = np.array([[0.0, -1.25, 0.0], [0.0, 1.25, 0.0]])
    mpc = FormationMPC(MPCConfig(avoidance="penalty-linear"), FormationSpec(offsets=offsets))
    method = mpc.method
    assert isinstance(method, LinearPenaltyAvoidance)
    ref = np.tile([0.0, 0.0, -5.0], (21, 1))
    for closing, in_danger in ((0.01, False), (0.75, True)):
        x0 = np.array([[0.0, -1.25, -5.0, 0.0, closing, 0.0],
                       [0.0, 1.25, -5.0, 0.0, -closing, 0.0]])
        tick = mpc._tick(x0, np.zeros((2, 3)), ref, np.zeros((21, 3)), [], None, math.inf)
        assert tick.pairs == ((0, 1),)
        _, pairs = method.active(tick)
        assert (pairs == [(0, 1)]) is in_danger, (closing, pairs)


def test_a_confined_drones_trust_box_holds_the_move_its_half_space_asks_for():
    """A warm start through the far side of a pillar gets the half-space of the drone's own side
    (side_normal), which asks for a larger move than the clearance says; the trust box of a drone
    that has a pair left out of the problem must hold that move, else the QP is infeasible (its
    slack takes it and the tick fails, after hundreds of ADMM iterations)."""
    from service.mpc.avoidance.geometry import linearised_halfspaces
    from service.mpc.avoidance.selection import select
    from service.mpc.problem import Tick

    cfg = MPCConfig()
    mpc = FormationMPC(cfg, FormationSpec(offsets=np.array([[0.0, 0.0, 0.0], [0.0, 30.0, 0.0]])))
    prob, k, ap = mpc.problem, cfg.horizon, cfg.avoidance_params
    x0 = np.array([[0.0, 0.3, -5.0, 3.0, 0.0, 0.0], [0.0, 30.0, -5.0, 3.0, 0.0, 0.0]])
    guess_u = np.zeros((cfg.control_horizon, 2, 3))
    guess_u[:, 0, 1] = -0.6  # the old plan veers to the pillar's far (-y) side
    pillar = Cylinder("pillar", (5.0, 0.0), 0.5)
    tick = Tick(x0=x0, u_prev=np.zeros((2, 3)), xd=np.zeros((k + 1, 2, 6)),
                drel=np.zeros((k + 1, 0, 3)), obstacles=(pillar,), obstacle_pairs=((0, 0),),
                pairs=((0, 1),), guess_u=guess_u, guess_x=prob.plan_states(x0, guess_u),
                warm_from_solution=True)
    rho, combos, pairs, _, ubx = select(prob, tick)
    assert combos == [(0, 0)] and pairs == ()  # drone 0 is confined (its pair is left out)
    times = cfg.dt * np.arange(1, k + 1)
    pts = tick.guess_x[1:, 0, :3]
    inflated = ap.r_drone + ap.margin
    nrm, off = linearised_halfspaces(pillar, pts, times, x0[:1], inflated)
    need = off + inflated - np.einsum("sa,sa->s", nrm, pts)
    assert np.max(need) > 1.5  # more than the clearance-based growth gives here
    reach = cfg.limits.a_max * times ** 2
    assert np.all(rho[:, 0] >= np.minimum(reach, need) - 1e-9)
    # The box itself admits a point on the half-space at every step.
    y = prob.layout.pos_idx()[1:, 0, 1]
    bound = off + inflated
    assert np.all((nrm[:, 1] <= 0.0) | (ubx[y] * nrm[:, 1] >= bound - 1e-9)
                  | (need > reach))



def test_an_nlp_without_the_time_for_an_iteration_flies_the_qp_plan():
    """IPOPT checks its stop only between iterations: when its share of the time left does not
    hold the iterations it is expected to take, it is not started and the polyhedral QP's plan
    is solved instead, a checked plan like any other."""
    from service.mpc.avoidance.explicit import ExplicitAvoidance

    class SlowIpopt(ExplicitAvoidance):
        def iteration_s(self):
            return 1e3

    mpc = FormationMPC(MPCConfig(avoidance="explicit"), FormationSpec(offsets=np.zeros((1, 3))))
    mpc.method = SlowIpopt(mpc.problem)
    out = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=60.0)
    assert "IPOPT not started" in out.status and "polyhedral QP plan" in out.status
    assert np.all(np.isfinite(out.u)) and np.all(np.isfinite(out.x))
    assert out.success, out.status
    assert out.min_clearance_m > 0.0
    # With the time for it, IPOPT runs.
    mpc.method = ExplicitAvoidance(mpc.problem)
    ran = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=60.0)
    assert ran.status.startswith("ipopt"), ran.status


def test_penalty_linear_qp_without_rows_reserves_no_pair_rows(monkeypatch):
    # Three drones in a line: the backstop QP reserves every pair before flight, the QP without
    # rows none (it never gets avoidance rows). Reserved rows would not only cost every ADMM
    # iteration: their slacks' weight (SLACK_WEIGHT in q) loosens OSQP's relative dual
    # tolerance, and the QP stopped "solved" up to 0.8 m/s^2 from its optimum.
    x0 = np.array([[0.0, 3.0 * k, -5.0, 1.0, 0.0, 0.0] for k in range(3)])
    offsets = x0[:, :3] - x0[:, :3].mean(axis=0)
    cfg = MPCConfig(avoidance="penalty-linear")
    mpc = FormationMPC(cfg, FormationSpec(offsets=offsets))
    k = cfg.horizon
    vel = np.array([2.0, 0.0, 0.0])
    ref = x0[:, :3].mean(axis=0) + cfg.dt * np.arange(k + 1)[:, None] * vel
    mpc.warm_up(x0, np.zeros((3, 3)), ref, np.tile(vel, (k + 1, 1)))
    method = mpc.method
    assert method._guarded is not None and len(method._guarded._pairs) == 3
    assert method._qp._pairs == ()
    tick = mpc._tick(x0, np.zeros((3, 3)), ref, np.tile(vel, (k + 1, 1)), (), None, math.inf)
    free = dataclasses.replace(tick, obstacle_pairs=(), pairs=())
    plan = method._qp.solve(free)
    assert plan.ok
    monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "eps_abs", 1e-8)
    monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "eps_rel", 1e-8)
    monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "max_iter", 100000)
    accurate = PolyhedralAvoidance(mpc.problem, reserve_pairs=False)
    accurate.prepare(free, 0)
    exact = accurate.solve(free)
    assert exact.ok
    np.testing.assert_allclose(plan.u_blocks, exact.u_blocks, atol=1e-2)


def between_two_pillars(method, obstacle_slots):
    """A drone flying between two pillars, warmed up with ``obstacle_slots`` slots per drone;
    returns (mpc, solve arguments)."""
    cfg = MPCConfig(avoidance=method)
    mpc = FormationMPC(cfg, FormationSpec(offsets=np.zeros((1, 3))))
    k = cfg.horizon
    x0 = np.array([[0.0, 0.0, -5.0, 2.0, 0.0, 0.0]])
    vel = np.array([2.0, 0.0, 0.0])
    ref = x0[0, :3] + cfg.dt * np.arange(k + 1)[:, None] * vel
    pillars = [Cylinder("north", (3.0, 1.6), 0.6), Cylinder("south", (3.0, -1.6), 0.6)]
    args = (x0, np.zeros((1, 3)), ref, np.tile(vel, (k + 1, 1)), pillars)
    mpc.warm_up(*args, obstacle_slots=obstacle_slots)
    return mpc, args


def test_a_tick_needing_more_rows_than_reserved_holds_the_rest_by_axis_bounds():
    """After warm-up no tick rebuilds the QP (40-75 ms of set-up at N = 16): terms that fit no
    reserved row are kept apart by bounds on one coordinate instead, and the plan stays clear."""
    mpc, args = between_two_pillars("polyhedral", obstacle_slots=1)
    builds = mpc.builds
    out = mpc.solve(*args, budget_s=60.0)
    assert mpc.builds == builds
    assert "1 obstacle and 0 pair terms over the 1 reserved slots held by axis bounds" \
        in out.status
    assert out.success, out.status
    assert out.min_clearance_m > 0.0
    for pillar in args[4]:
        assert np.min(clearance(pillar, out.x[1:, 0, :3])) > R_DRONE


def test_axis_bounds_separate_along_one_coordinate():
    from service.mpc.avoidance.polyhedral import axis_bounds
    from service.mpc.avoidance.selection import select

    mpc, (x0, u_prev, ref, vel, pillars) = between_two_pillars("polyhedral", 2)
    tick = mpc._tick(x0, u_prev, ref, vel, pillars, None, math.inf)
    _, combos, _, lbx, ubx = select(mpc.problem, tick)
    assert len(combos) == 2
    lo, hi = axis_bounds(mpc.problem, tick, combos, [], lbx, ubx)
    pos = mpc.problem.layout.pos_idx()[1:, 0]  # (K, 3)
    ap = mpc.config.avoidance_params
    need = 0.6 + ap.r_drone + ap.margin
    # At every step each pillar is excluded by one bound: some coordinate kept beyond the
    # pillar's extent along it plus R_drone + margin (x while the pillars are ahead, y beside).
    for s in range(mpc.config.horizon):
        for c in ((3.0, 1.6), (3.0, -1.6)):
            assert any(lo[pos[s, a]] >= c[a] + need - 1e-9 or hi[pos[s, a]] <= c[a] - need + 1e-9
                       for a in range(2)), (s, c)
    assert np.all(lo >= lbx) and np.all(hi <= ubx)
    vertical = pos[:, 2]
    assert np.array_equal(lo[vertical], lbx[vertical]) and np.array_equal(hi[vertical],
                                                                          ubx[vertical])


def test_the_refactorisation_is_sized_by_its_recent_maximum_and_that_ages_out():
    """One slow refactorisation among fast ones stops a refresh that would not fit (the median
    would have started it), and each tick that keeps its normals shrinks it until one fits."""
    from collections import deque

    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((1, 3))))
    first = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=math.inf)
    assert first.success, first.status
    method = mpc.method
    method._refactors = deque([1e-3] * 7 + [100.0], maxlen=polyhedral.REFACTOR_WINDOW)
    assert method.typical_refactor_s() == pytest.approx(1e-3)
    assert method.refactor_s() == 100.0
    done = method.refactorisations
    second = solve_near_pillar(mpc, (1.45, -1.0), (0.0, 1.0), budget_s=60.0)
    assert "last tick's normals kept" in second.status
    assert method.refactorisations == done
    assert method.refactor_s() == pytest.approx(100.0 * polyhedral.REFACTOR_DECAY)
    for _ in range(10):
        solve_near_pillar(mpc, (1.45, -1.0), (0.0, 1.0), budget_s=60.0)
    assert method.refactorisations > done  # aged below 60 s / REFACTOR_HEADROOM: refreshed


def test_prepare_times_the_refactorisation_before_flight():
    mpc, (x0, u_prev, ref, vel, pillars) = between_two_pillars("polyhedral", obstacle_slots=2)
    fresh = PolyhedralAvoidance(mpc.problem)
    assert fresh.refactor_s() == 0.0
    fresh.prepare(mpc._tick(x0, u_prev, ref, vel, pillars, None, math.inf), 2)
    assert len(fresh._refactors) == polyhedral.PREPARE_REFACTORS
    assert fresh.refactor_s() > 0.0 and fresh.refactorisations == 0


def test_prepare_ends_osqps_first_run_so_a_first_solve_in_flight_counts_its_refactorisation(
        monkeypatch):
    """OSQP's time limit counts the set-up instead of the updates in the first solve after a
    set-up: a QP first solved in flight (an NLP's fallback, penalty-linear's backstop) ran its
    refactorisation outside the limit (forest explicit's first tick: 73 ms against 49 left).
    prepare() therefore solves once, after its timed refactorisations."""
    calls = []
    real = polyhedral.new_osqp

    class Recording:
        def __init__(self):
            self._inner = real()

        def __getattr__(self, name):
            attr = getattr(self._inner, name)
            if callable(attr):
                def call(*args, **kwargs):
                    calls.append(name)
                    return attr(*args, **kwargs)
                return call
            return attr

    monkeypatch.setattr(polyhedral, "new_osqp", Recording)
    mpc, (x0, u_prev, ref, vel, pillars) = between_two_pillars("polyhedral", obstacle_slots=2)
    fresh = PolyhedralAvoidance(mpc.problem)
    calls.clear()
    fresh.prepare(mpc._tick(x0, u_prev, ref, vel, pillars, None, math.inf), 2)
    assert calls[0] == "setup" and calls.count("update") == polyhedral.PREPARE_REFACTORS
    assert calls[-1] == "solve"


def test_ipopts_stop_asks_before_an_iteration_that_would_end_past_the_deadline():
    import time

    from service.mpc.avoidance.nlp import _Deadline

    stop = _Deadline(3, 2)
    stop.deadline = time.perf_counter() + 10.0
    assert stop.eval([]) == [0.0]
    stop.next_iteration_s = 20.0  # the next iteration would end 10 s past the deadline
    assert stop.eval([]) == [1.0]
    assert len(stop.stamps) == 2 and stop.stamps[0] <= stop.stamps[1]


def test_an_nlp_times_its_initialisation_and_iterations_from_the_callback():
    from service.mpc.avoidance import nlp

    mpc = FormationMPC(MPCConfig(avoidance="explicit"), FormationSpec(offsets=np.zeros((1, 3))))
    out = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=60.0)
    assert out.status.startswith("ipopt"), out.status
    method = mpc.method
    assert method.init_s() > 0.0 and method.iteration_s() > 0.0
    assert len(method._iterations_s) == min(out.iterations, nlp.ITERATION_WINDOW)


def test_a_barrier_without_a_strictly_feasible_guess_flies_the_qp_plan():
    """IPOPT would stop at once on a guess where Eq. 10 is undefined (Invalid_Number_Detected):
    the polyhedral QP's plan is solved instead and the status says why."""
    from service.mpc.avoidance.log_barrier import LogBarrierAvoidance

    class NoGuess(LogBarrierAvoidance):
        def prepare_guess(self, tick, u0, combos, pairs):
            return None

    mpc = FormationMPC(MPCConfig(avoidance="log-barrier"),
                       FormationSpec(offsets=np.zeros((1, 3))))
    mpc.method = NoGuess(mpc.problem)
    out = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=60.0)
    assert out.status.startswith("osqp") and "no initial guess inside" in out.status
    assert out.success, out.status
    assert np.all(np.isfinite(out.u)) and out.min_clearance_m > 0.0


def test_penalty_linear_skips_its_plan_without_rows_while_it_is_dear_and_useless():
    """Where the penalty plan needed the backstop on FREE_SKIP_AFTER ticks running and its QP
    is dear, the backstop QP gets the whole budget (the QP without rows is tried again every
    FREE_RETRY_EVERY-th tick); a cheap one (case2: ~1 ms) is never skipped."""
    import time
    from collections import deque

    from service.mpc.avoidance import penalty_linear

    mpc, args = between_two_pillars("penalty-linear", obstacle_slots=2)
    method = mpc.method
    method._backstop_run = penalty_linear.FREE_SKIP_AFTER
    tick = mpc._tick(*args, None, time.perf_counter() + 60.0)
    method._free_s = deque([1e-3])
    assert not method.skips_free(tick)
    method._free_s = deque([1.0])
    assert method.skips_free(tick)
    assert not method.skips_free(dataclasses.replace(tick, deadline=math.inf))
    statuses = []
    for _ in range(penalty_linear.FREE_RETRY_EVERY):
        method._backstop_run = max(method._backstop_run, penalty_linear.FREE_SKIP_AFTER)
        method._free_s = deque([1.0])
        out = mpc.solve(*args, budget_s=60.0)
        assert np.all(np.isfinite(out.u))
        statuses.append("penalty plan not solved" in out.status)
    assert statuses == [True] * (penalty_linear.FREE_RETRY_EVERY - 1) + [False]


def test_rows_whose_normals_cannot_be_kept_are_held_by_axis_bounds():
    """A tick without the time to refactor keeps last tick's normals, but a vertical one (the
    top of a box the drone flies over) is no valid horizontal separation to keep: that term is
    held by a bound on the drone's altitude instead of no QP at all."""
    mpc = slow_refactor_mpc()
    box = Prism("box", ((1.0, -2.0), (4.0, -2.0), (4.0, 2.0), (1.0, 2.0)), z_min=-2.0, z_max=0.0)
    x0 = np.array([[0.0, 0.0, -2.9, 1.5, 0.0, 0.0]])
    ref = np.tile([8.0, 0.0, -2.9], (21, 1))
    first = mpc.solve(x0, np.zeros((1, 3)), ref, np.zeros((21, 3)), [box], budget_s=math.inf)
    assert first.success, first.status
    second = mpc.solve(first.x[1], first.first_input(), ref, np.zeros((21, 3)), [box],
                       budget_s=60.0)
    assert "last tick's normals kept" in second.status
    assert "1 obstacle and 0 pair terms without normals to keep held by axis bounds" \
        in second.status
    assert second.success, second.status
    assert np.min(clearance(box, second.x[1:, 0, :3])) > R_DRONE


def _regularised_iterations(mpc) -> int:
    """IPOPT iterations of the last solve whose KKT system needed an inertia correction."""
    stats = mpc.method._solver.stats()
    return sum(1 for r in stats["iterations"]["regularization_size"] if r > 0)


def test_the_log_barrier_solves_with_lbfgs_so_no_iteration_is_inertia_corrected():
    """Eq. 10's exact Hessian is indefinite near an obstacle (-log of a convex distance): on this
    tick IPOPT corrects its inertia, refactoring an iteration's KKT system with no stop between.
    The log barrier's own Hessian (MPCConfig.nlp_hessian = "method") is L-BFGS, positive
    definite by construction, and solves the same tick without one."""
    pillar = Cylinder("pillar", (0.0, 0.0), 0.5)
    x0 = np.array([[-3.0, 1.8, -5.0, 1.0, -1.0, 0.0]])
    ref = np.tile([8.0, 0.0, -5.0], (21, 1))
    corrected = {}
    for hessian in ("exact", "method"):
        mpc = FormationMPC(MPCConfig(avoidance="log-barrier", nlp_hessian=hessian),
                           FormationSpec(offsets=np.zeros((1, 3))))
        out = mpc.solve(x0, np.zeros((1, 3)), ref, np.zeros((21, 3)), [pillar], budget_s=60.0)
        assert out.success and out.status.startswith("ipopt"), out.status
        assert out.min_clearance_m > 0.0
        corrected[hessian] = _regularised_iterations(mpc)
    assert corrected["exact"] >= 1 and corrected["method"] == 0, corrected


def test_nlp_hessian_is_validated_and_reaches_the_explicit_method_too():
    with pytest.raises(ConfigError, match="nlp_hessian"):
        MPCConfig(nlp_hessian="newton")
    from service.mpc.avoidance.explicit import ExplicitAvoidance
    from service.mpc.avoidance.log_barrier import LogBarrierAvoidance

    assert (ExplicitAvoidance.hessian, LogBarrierAvoidance.hessian) == ("exact", "limited-memory")
    mpc = FormationMPC(MPCConfig(avoidance="explicit", nlp_hessian="limited-memory"),
                       FormationSpec(offsets=np.zeros((1, 3))))
    assert mpc.method._hessian() == "limited-memory"
    out = solve_near_pillar(mpc, (-1.0, 1.45), (1.0, 0.0), budget_s=60.0)
    assert out.success and out.status.startswith("ipopt"), out.status
    assert _regularised_iterations(mpc) == 0


def _swerve(mpc):
    """A drone at 1 m/s with a pillar ahead, a little off its track: ``mpc.solve``'s arguments
    (without the budget)."""
    ts = np.arange(mpc.config.horizon + 1) * mpc.config.dt
    ref = np.stack([ts, np.zeros_like(ts), np.full_like(ts, -5.0)], axis=1)
    return (np.array([[0.0, 0.0, -5.0, 1.0, 0.0, 0.0]]), np.zeros((1, 3)), ref,
            np.tile([1.0, 0.0, 0.0], (len(ts), 1)), [Cylinder("pillar", (2.5, 0.8), 1.0)])


def _swerve_plan(monkeypatch, *, polish_below_s, eps_rel, eps_abs=None):
    """The swerve's first (cold) plan."""
    monkeypatch.setattr(polyhedral, "POLISH_MAX_REFACTOR_S", polish_below_s)
    monkeypatch.setattr(polyhedral, "OSQP_EPS_REL", eps_rel)
    monkeypatch.setattr(polyhedral, "OSQP_EPS_REL_POLISHED", eps_rel)
    monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "eps_rel", eps_rel)
    if eps_abs is not None:
        monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "eps_abs", eps_abs)
        monkeypatch.setitem(polyhedral.OSQP_SETTINGS, "max_iter", 200_000)
    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((1, 3))))
    res = mpc.solve(*_swerve(mpc), budget_s=math.inf)
    assert res.success and res.n_obstacle_terms == 1, res.status
    return res, mpc.method


def test_a_qp_cheap_to_factor_is_polished_to_its_exact_optimum(monkeypatch):
    """Where a refactorisation is cheap OSQP polishes: from ADMM's active set it solves the
    reduced KKT system, which is the optimum itself. ADMM's own stop at the flight tolerance
    (its dual test is relative to the slacks' weight) leaves the plan far from it."""
    with monkeypatch.context() as m:
        exact, _ = _swerve_plan(m, polish_below_s=0.0, eps_rel=1e-8, eps_abs=1e-8)
    with monkeypatch.context() as m:
        admm, method = _swerve_plan(m, polish_below_s=0.0,
                                    eps_rel=polyhedral.OSQP_EPS_REL_POLISHED)
        assert method.polished == 0
    polished, method = _swerve_plan(monkeypatch,
                                    polish_below_s=polyhedral.POLISH_MAX_REFACTOR_S,
                                    eps_rel=polyhedral.OSQP_EPS_REL_POLISHED)
    assert method.polished == 1
    assert np.max(np.abs(polished.u - exact.u)) < 2e-3
    assert np.max(np.abs(admm.u - exact.u)) > 0.1


def test_a_qp_dear_to_factor_or_not_yet_timed_is_not_polished():
    """Where the factorisation is dear (forest's 15-45 ms), a polish would cost another one.
    A QP method built in flight (an NLP's fallback) decides on its first refactorisation, timed
    in its first solve (the first update sends A), not on none."""
    fresh = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((1, 3))))
    tick = fresh._tick(*_swerve(fresh), None, math.inf)
    assert not fresh.method._polishing
    fresh.method.solve(tick)
    assert fresh.method._polishing and len(fresh.method._refactors) == 1
    mpc = FormationMPC(MPCConfig(), FormationSpec(offsets=np.zeros((1, 3))))
    mpc.method._refactors.extend([2.0 * polyhedral.POLISH_MAX_REFACTOR_S] * 8)
    res = mpc.solve(*_swerve(mpc), budget_s=math.inf)
    assert res.success, res.status
    assert mpc.method.polished == 0
