"""The distributed formation MPC (service.mpc.distributed): closed-loop outcomes on the paper
cases and the forest, the pairwise-safety argument of its buffered-Voronoi half-spaces, and a
vehicle whose solve fails braking alone while the others fly on."""

import dataclasses
import itertools

import numpy as np
import pytest
from conftest import (
    assert_clear_in_continuous_time,
    assert_completed_without_collision,
    assert_formation_kept,
)
from engine_doubles import WrappedEngine
from hypothesis import given, settings
from hypothesis import strategies as st

from service.mpc import ConfigError, MPCConfig
from service.mpc.distributed import (
    DistributedMPC,
    cell_neighbours,
    neighbour_pairs,
    neighbour_radius,
    pair_halfspaces,
    required_separation,
)
from service.mpc.fallback import braking_input
from service.reference import reference_window
from service.scenario import load_scenario
from service.simulation import simulate


# ------------------------------------------------------------------------ closed loop
@pytest.fixture(scope="module", params=["case1", "case2", "forest"])
def run(request):
    scenario = load_scenario(request.param)
    return scenario, simulate(scenario, controller=DistributedMPC(scenario.mpc,
                                                                  scenario.formation))


def test_completes_without_collision(run) -> None:
    scenario, result = run
    assert_completed_without_collision(scenario, result.metrics)


def test_continuous_time_clearance_and_separation(run) -> None:
    scenario, result = run
    assert_clear_in_continuous_time(scenario, result.metrics)


def test_formation_is_kept(run) -> None:
    _, result = run
    assert_formation_kept(result.metrics)
    assert result.metrics["min_clearance_m"] < 1.0  # the obstacles were in the way


def test_reports_the_slowest_vehicle(run) -> None:
    _, result = run
    m = result.metrics
    # The fleet's tick contains every vehicle's solve, so it is at least the slowest one.
    assert 0.0 < m["agent_solve_ms_max_median"] <= m["solve_ms_median"]
    assert m["fallbacks_agent_braking"] <= m["solver_failures"]


# ------------------------------------------------------------------- pairwise safety
def _project_inside(x: np.ndarray, n: np.ndarray, h: np.ndarray) -> np.ndarray:
    """x moved onto its half-space n . x <= h where it is outside (rows of S points)."""
    excess = np.maximum(np.einsum("sa,sa->s", n, x) - h, 0.0)
    return x - excess[:, None] * n


coords = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
points = st.lists(st.tuples(coords, coords, coords), min_size=1, max_size=6)


@settings(max_examples=300, deadline=None)
@given(pred=points, data=st.data(), separation=st.floats(0.1, 5.0),
       coincide=st.booleans())
def test_each_satisfying_its_half_implies_the_pair_keeps_its_separation(
        pred, data, separation, coincide) -> None:
    p_i = np.array(pred)
    s = len(pred)
    p_j = p_i.copy() if coincide else np.array(
        data.draw(st.lists(st.tuples(coords, coords, coords), min_size=s, max_size=s)))
    x_i = np.array(data.draw(st.lists(st.tuples(coords, coords, coords), min_size=s,
                                      max_size=s)))
    x_j = np.array(data.draw(st.lists(st.tuples(coords, coords, coords), min_size=s,
                                      max_size=s)))
    fallback = np.array(data.draw(st.tuples(coords, coords, coords)))
    # i < j: i computes its half from its own viewpoint, j from the other end.
    n_i, h_i = pair_halfspaces(p_i, p_j, separation, own_first=True, fallback=fallback)
    n_j, h_j = pair_halfspaces(p_j, p_i, separation, own_first=False, fallback=fallback)
    np.testing.assert_allclose(n_j, -n_i)
    np.testing.assert_allclose(np.linalg.norm(n_i, axis=1), 1.0)
    x_i = _project_inside(x_i, n_i, h_i)
    x_j = _project_inside(x_j, n_j, h_j)
    assert np.all(np.einsum("sa,sa->s", n_i, x_i) <= h_i + 1e-9)
    assert np.all(np.einsum("sa,sa->s", n_j, x_j) <= h_j + 1e-9)
    gap = np.linalg.norm(x_j - x_i, axis=1)
    assert np.all(gap >= separation - 1e-6), gap.min()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(5, 24), flatness=st.sampled_from(
    [1.0, 1e-3, 0.0]), separation=st.floats(0.1, 2.0))
def test_the_cell_neighbours_rows_admit_exactly_what_all_rows_admit(
        seed, n, flatness, separation) -> None:
    """Leaving out the rows of non-Delaunay neighbours changes no buffered Voronoi cell: every
    point that satisfies vehicle i's rows against its cell neighbours satisfies all its rows."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-10.0, 10.0, (n, 3)) * np.array([1.0, 1.0, flatness])
    cells = cell_neighbours(pts[None])[0]
    assert np.array_equal(cells, cells.T)
    probe = rng.uniform(-12.0, 12.0, (4000, 3)) * np.array([1.0, 1.0, max(flatness, 1e-3)])
    for i in range(n):
        others = [j for j in range(n) if j != i]
        first = np.array(others) > i
        nrm, h = pair_halfspaces(np.broadcast_to(pts[i], (n - 1, 3)), pts[others], separation,
                                 own_first=first)
        excess = np.max(probe @ nrm.T - h, axis=1)  # > 0: outside i's buffered cell
        kept = cells[i, others]
        kept_ok = np.all(probe @ nrm[kept].T <= h[kept], axis=1)
        assert np.all(excess[kept_ok] <= 1e-6), (i, excess[kept_ok].max())


def test_neighbours_are_every_pair_within_the_radius() -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform(-30, 30, size=(60, 3))
    radius = 9.0
    brute = {(i, j) for i, j in itertools.combinations(range(60), 2)
             if np.linalg.norm(pos[i] - pos[j]) < radius}
    assert {tuple(p) for p in neighbour_pairs(pos, radius).tolist()} == brute
    assert neighbour_pairs(pos[:1], radius).shape == (0, 2)


def test_separation_and_radius_follow_the_config() -> None:
    cfg = MPCConfig()
    ap, lim = cfg.avoidance_params, cfg.limits
    d = required_separation(cfg)
    assert d == pytest.approx(2 * ap.r_drone + ap.margin + lim.v_max * cfg.dt)
    assert neighbour_radius(cfg) == pytest.approx(2 * lim.v_max * cfg.horizon * cfg.dt + d)


def test_head_on_pair_plans_keep_the_separation() -> None:
    """Two vehicles flying at each other: after a few ticks of the closed loop on the solved
    plans, every planned sample of both keeps the required separation."""
    from service.mpc import FormationSpec

    cfg = MPCConfig(horizon=15, control_horizon=5)
    spec = FormationSpec(offsets=np.array([[-6.0, 0.0, 0.0], [6.0, 0.0, 0.0]]))
    ctrl = DistributedMPC(cfg, spec)
    # Each vehicle's slot is on the other's side: they must pass each other.
    x = np.zeros((2, 6))
    x[0, :3], x[1, :3] = (6.0, 0.05, 0.0), (-6.0, -0.05, 0.0)
    ref = np.zeros((cfg.horizon + 1, 3))
    u = np.zeros((2, 3))
    d = required_separation(cfg)
    for _ in range(40):
        result = ctrl.solve(x, u, ref, ref)
        assert result.flyable
        gap = np.linalg.norm(result.x[1:, 0, :3] - result.x[1:, 1, :3], axis=1)
        assert gap.min() >= d - 2.5e-2, gap.min()  # each side within its slack tolerance
        u = result.first_input()
        x = result.x[1]
    assert x[0, 0] < 0 < x[1, 0]  # they did pass


def test_another_speed_limit_and_offsets_fly_the_built_problems() -> None:
    """A join stage (other offsets) and a phase's speed limit need no new problems: the
    retuned controller plans what one built for that limit plans, and builds nothing."""
    import dataclasses

    from service.mpc import FormationSpec

    cruise = MPCConfig(horizon=15, control_horizon=5)
    slow = dataclasses.replace(cruise, limits=dataclasses.replace(cruise.limits, v_max=1.0))
    square = np.array([[2.0, 2.0, 0.0], [2.0, -2.0, 0.0], [-2.0, -2.0, 0.0], [-2.0, 2.0, 0.0]])
    x = np.zeros((4, 6))
    x[:, :3] = square
    ref_pos = np.zeros((cruise.horizon + 1, 3))
    ref_pos[:, 0] = np.linspace(0.0, 6.0, cruise.horizon + 1)
    ref_vel = np.tile([4.0, 0.0, 0.0], (cruise.horizon + 1, 1))
    ctrl = DistributedMPC(cruise, FormationSpec(offsets=square))
    fast = ctrl.solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    built = ctrl.builds
    assert built == 4 and np.abs(fast.x[..., 3:]).max() > 1.5
    ctrl.set_config(slow)
    ctrl.set_formation(FormationSpec(offsets=1.5 * square))
    ctrl.forget_warm_start()
    retuned = ctrl.solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    reference = DistributedMPC(slow, FormationSpec(offsets=1.5 * square)).solve(
        x, np.zeros((4, 3)), ref_pos, ref_vel)
    assert ctrl.builds == built
    assert np.abs(retuned.x[..., 3:]).max() <= 1.0
    # Same problem up to the solver state (its adapted step size): equal to its tolerance.
    np.testing.assert_allclose(retuned.u, reference.u, atol=1e-2)
    with pytest.raises(ConfigError, match="horizon"):
        ctrl.set_config(MPCConfig(horizon=10, control_horizon=5))
    with pytest.raises(ConfigError, match="drone count"):
        ctrl.set_formation(FormationSpec(offsets=square[:3]))


# ----------------------------------------------------------------- per-vehicle failure
def _lockstep(scenario, fault, ticks):
    """Two controllers fed the same states: one with the fault hook, one without; returns
    the last results of both."""
    cfg = scenario.mpc
    good = DistributedMPC(cfg, scenario.formation)
    bad = DistributedMPC(cfg, scenario.formation, fault=fault)
    x = scenario.initial_states.copy()
    u = np.zeros_like(x[:, :3])
    for k in range(ticks):
        ref_pos, ref_vel = reference_window(scenario.reference, k * cfg.dt, cfg.dt, cfg.horizon)
        a = good.solve(x, u, ref_pos, ref_vel)
        b = bad.solve(x, u, ref_pos, ref_vel)
        u = a.first_input()
        x = a.x[1]
    return a, b


def test_a_failed_vehicle_brakes_while_the_others_fly_their_solutions() -> None:
    scenario = load_scenario("case2")
    ticks, failing = 25, 1
    a, b = _lockstep(scenario, lambda i, t: i == failing and t == ticks - 1, ticks)
    assert a.success and not a.braked
    assert not b.success and b.braked == (failing,) and b.flyable
    assert f"vehicle {failing}: injected failure" in b.status and "corridor" in b.status
    others = [i for i in range(scenario.n_drones) if i != failing]
    # Within a tick the vehicles' problems are independent: the others' plans are unchanged.
    np.testing.assert_allclose(b.u[:, others], a.u[:, others], atol=1e-9)
    np.testing.assert_allclose(b.x[:, others], a.x[:, others], atol=1e-9)
    # The failed one brakes: never faster than now, nearly at rest at the end of its plan
    # (the braking QP tracks the braking plan's states with the tracking weights, so not
    # exactly at rest).
    speed = np.linalg.norm(b.x[:, failing, 3:], axis=-1)
    assert speed[0] > 0.5
    assert np.max(speed) <= speed[0] + 0.05
    assert speed[-1] < 0.2 * speed[0] and speed[-1] < np.linalg.norm(a.x[-1, failing, 3:])
    assert np.all(np.isfinite(b.u)) and np.max(np.abs(b.u)) <= scenario.mpc.limits.a_max + 1e-6
    assert b.agent_solve_times_s is not None and b.agent_solve_times_s.shape == (4,)


def test_a_vehicle_that_keeps_failing_stops_and_the_rest_complete() -> None:
    scenario = load_scenario("case2")
    start, failing = 60, 2
    ctrl = DistributedMPC(scenario.mpc, scenario.formation,
                          fault=lambda i, t: i == failing and t >= start)
    result = simulate(scenario, controller=ctrl)
    m = result.metrics
    assert m["collisions"] == 0, m
    assert m["min_separation_m"] >= 2 * scenario.mpc.avoidance_params.r_drone
    assert set(result.fallbacks[start:]) == {"agent-braking"}
    assert m["agent_braking_vehicle_ticks"] >= len(result.fallbacks) - start
    final = np.linalg.norm(result.states[-1, :, :3] - result.desired[-1], axis=1)
    others = [i for i in range(scenario.n_drones) if i != failing]
    assert np.all(final[others] <= scenario.goal_tolerance_m), final
    assert final[failing] > scenario.goal_tolerance_m  # it stopped on the way
    np.testing.assert_allclose(result.states[-1, failing, 3:], 0.0, atol=0.05)


def test_braking_fallback_without_any_solution_is_finite() -> None:
    scenario = load_scenario("case2")
    ctrl = DistributedMPC(scenario.mpc, scenario.formation, fault=lambda i, t: True)
    x = scenario.initial_states.copy()
    x[:, 3] = 1.0
    ref_pos, ref_vel = reference_window(scenario.reference, 0.0, scenario.mpc.dt,
                                        scenario.mpc.horizon)
    result = ctrl.solve(x, np.zeros((4, 3)), ref_pos, ref_vel)
    assert result.braked == (0, 1, 2, 3) and not result.success
    assert np.all(np.isfinite(result.x))
    # Everyone decelerates from the first step on, as the plain braking input would.
    assert np.all(np.sign(result.u[0, :, 0]) == np.sign(braking_input(x, scenario.mpc.limits,
                                                                      scenario.mpc.dt)[:, 0]))


# ------------------------------------------------------------------------ interface
def test_rejects_what_it_does_not_implement() -> None:
    scenario = load_scenario("case2")
    with pytest.raises(ConfigError, match="polyhedral"):
        DistributedMPC(load_scenario("case2", avoidance="explicit").mpc, scenario.formation)
    with pytest.raises(ConfigError, match="one \\(A, B\\) per vehicle"):
        DistributedMPC(scenario.mpc, scenario.formation,
                       model=[(np.eye(6), np.zeros((6, 3)))] * 2)
    with pytest.raises(ConfigError, match="engine"):
        DistributedMPC(scenario.mpc, scenario.formation, engine="carrier-pigeon")
    ctrl = DistributedMPC(scenario.mpc, scenario.formation)
    with pytest.raises(ConfigError, match="x0"):
        ctrl.solve(np.zeros((3, 6)), np.zeros((4, 3)), np.zeros((21, 3)), np.zeros((21, 3)))


def test_each_vehicle_flies_its_own_model() -> None:
    """A mixed fleet: vehicle 0 has half the control authority (B / 2); its plan follows its
    own model exactly."""
    from service.mpc import double_integrator

    scenario = load_scenario("case2")
    cfg = scenario.mpc
    a, b = double_integrator(cfg.dt)
    models = [(a, b / 2)] + [(a, b)] * (scenario.n_drones - 1)
    ctrl = DistributedMPC(cfg, scenario.formation, model=models)
    ref_pos, ref_vel = reference_window(scenario.reference, 0.0, cfg.dt, cfg.horizon)
    result = ctrl.solve(scenario.initial_states, np.zeros((4, 3)), ref_pos, ref_vel)
    assert result.success
    for i, (ai, bi) in enumerate(models):
        for s in range(cfg.horizon):
            step = ai @ result.x[s, i] + bi @ result.u[s, i]
            np.testing.assert_allclose(result.x[s + 1, i], step, atol=1e-9)
    ctrl.reset()
    warmed = ctrl.warm_up(scenario.initial_states, np.zeros((4, 3)), ref_pos, ref_vel)
    assert warmed.success


def test_an_engine_from_outside_gets_picklable_ticks_and_gives_the_local_outcome() -> None:
    """What a process or Ray engine relies on: the agent factory and every tick pickle, and an
    engine built from the factory elsewhere reproduces the local engine's plans."""
    import pickle

    class PickledEngine(WrappedEngine):
        name = "pickled"

        def __init__(self, factory, n) -> None:
            super().__init__(pickle.loads(pickle.dumps(factory)), n)
            self.batches = 0

        def solve(self, ticks):
            self.batches += 1
            plans = self.inner.solve(pickle.loads(pickle.dumps(list(ticks))))
            return pickle.loads(pickle.dumps(plans))

    scenario = load_scenario("case2", duration_s=3.0)
    local = simulate(scenario, controller=DistributedMPC(scenario.mpc, scenario.formation))
    ctrl = DistributedMPC(scenario.mpc, scenario.formation, engine=PickledEngine)
    remote = simulate(scenario, controller=ctrl)
    assert ctrl.engine.batches == len(remote.fallbacks) + 1  # + the warm-up
    assert "(pickled)" in remote.statuses[0]
    np.testing.assert_allclose(remote.inputs, local.inputs, atol=1e-12)


def test_both_ends_of_a_pair_get_exactly_opposite_rows_also_with_kept_normals() -> None:
    """The coordinator keeps a pair's normals while they turn little (so that OSQP need not
    refactor); whatever it sends, vehicle i's row against j and j's against i must be the same
    plane with opposite normals, d apart - the pairwise-safety argument's premise."""
    from service.mpc.distributed import LocalEngine

    seen: list[list] = []

    class Recording(LocalEngine):
        def solve(self, ticks):
            seen.append(list(ticks))
            return super().solve(ticks)

    scenario = load_scenario("forest", duration_s=4.0)
    ctrl = DistributedMPC(scenario.mpc, scenario.formation, engine=Recording)
    simulate(scenario, controller=ctrl)
    d = required_separation(scenario.mpc)
    kept = checked = 0
    last: dict[tuple[int, int], np.ndarray] = {}
    for ticks in seen[1:]:
        by_index = {t.index: t for t in ticks}
        for t in ticks:
            for j, n_ij, x_j in zip(t.neighbours, t.neighbour_n, t.neighbour_x, strict=True):
                other = by_index[j]
                n_ji = other.neighbour_n[other.neighbours.index(t.index)]
                assert np.array_equal(n_ji, -n_ij)
                np.testing.assert_allclose(np.linalg.norm(n_ij, axis=1), 1.0, atol=1e-12)
                # i: n . x_i <= n . m - d/2, j: -n . x_j <= -n . m - d/2 (agent._rows' h)
                h_i = 0.5 * np.einsum("ka,ka->k", n_ij, t.guess_x[1:, :3] + x_j[1:]) - 0.5 * d
                x_i = other.neighbour_x[other.neighbours.index(t.index)]
                h_j = 0.5 * np.einsum("ka,ka->k", n_ji, other.guess_x[1:, :3] + x_i[1:]) \
                    - 0.5 * d
                np.testing.assert_allclose(h_i + h_j, -d, atol=1e-9)
                checked += 1
                if t.index < j:
                    key = (t.index, j)
                    kept += int(key in last and np.array_equal(last[key], n_ij))
                    last[key] = n_ij
    assert checked > 100 and kept > 0


def test_the_batched_cylinder_rows_are_the_generic_ones() -> None:
    """agent.obstacle_rows computes the unbounded cylinders of every vehicle of a batch at once;
    its rows are those of the generic per-obstacle path (geometry.obstacle_halfspaces and the
    "inside" rule), for two vehicles sharing some obstacles."""
    from service.mpc import Cylinder, Prism
    from service.mpc.distributed.agent import obstacle_rows

    cfg = MPCConfig(horizon=12, control_horizon=4)
    k = cfg.horizon
    times = cfg.dt * np.arange(1, k + 1)
    x0 = np.array([[0.0, 0.0, 5.0, 1.5, 0.2, 0.0], [1.0, -3.0, 5.0, 0.5, 1.0, 0.0]])
    pts = x0[:, None, :3] + times[None, :, None] * x0[:, None, 3:]
    obstacles = (
        Cylinder("far", (6.0, 3.0), 1.0),
        Cylinder("crossing", (2.0, -4.0), 0.8, velocity=(0.0, 2.0)),
        Cylinder("on the path", (1.2, 0.15), 0.6),    # vehicle 0's prediction runs inside it
        Cylinder("bounded", (4.0, -1.0), 0.5, z_max=3.0),   # generic path
        Prism("box", ((3.0, 2.0), (4.0, 2.0), (4.0, 3.0), (3.0, 3.0))),
    )
    rows = obstacles + obstacles[:3]
    owner = np.array([0] * len(obstacles) + [1] * 3)
    fast_c, fast_l, where, _, _ = obstacle_rows(rows, owner, pts, x0, times, 0.5)
    slow_c, slow_l, none, _, _ = obstacle_rows(rows, owner, pts, x0, times, 0.5, fast=False)
    assert sorted(where) == [0, 1, 2, 5, 6, 7] and not none
    np.testing.assert_allclose(fast_c, slow_c, atol=1e-12)
    np.testing.assert_allclose(fast_l, slow_l, atol=1e-12)


def test_a_batch_solves_each_vehicle_as_it_would_alone() -> None:
    """agent.solve_batch does the rows, gradients, projection and propagation for the whole
    batch at once; every vehicle's plan is the one it gets solved alone (so any split of the
    fleet over workers flies the same plans), and a malformed tick names its field."""
    from service.mpc.distributed import AgentBuilder, LocalEngine
    from service.mpc.distributed.agent import solve_batch

    seen: list[list] = []
    builders: list[AgentBuilder] = []

    class Recording(LocalEngine):
        def __init__(self, factory, n) -> None:
            builders.append(factory)
            super().__init__(factory, n)

        def solve(self, ticks):
            seen.append(list(ticks))
            return super().solve(ticks)

    scenario = load_scenario("forest", duration_s=1.5)
    simulate(scenario, controller=DistributedMPC(scenario.mpc, scenario.formation,
                                                 engine=Recording))
    n = scenario.n_drones
    together = [builders[0](i) for i in range(n)]
    alone = [builders[0](i) for i in range(n)]
    assert any(t.obstacles for t in seen[-1]) and any(t.neighbours for t in seen[-1])
    for ticks in seen:
        batch = solve_batch([together[t.index] for t in ticks], ticks)
        for t, plan in zip(ticks, batch, strict=True):
            single = alone[t.index].solve(t)
            assert (plan.ok, plan.status) == (single.ok, single.status)
            np.testing.assert_allclose(plan.u, single.u, atol=1e-12)
            np.testing.assert_allclose(plan.x, single.x, atol=1e-12)
    bad = dataclasses.replace(seen[0][0], x0=np.zeros(5))
    with pytest.raises(ValueError, match=r"AgentTick\.x0 must be \(6,\)"):
        solve_batch([together[0]], [bad])


def test_the_local_engine_flies_the_same_plans_on_two_threads_as_on_one() -> None:
    """The local engine runs every other vehicle's ADMM solve on a second thread (OSQP releases
    the GIL): the plans are the one-thread plans to the last bit, and close() stops the
    thread."""
    import os

    from service.mpc.distributed import LocalEngine

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: the local engine keeps to one thread")

    class OneThread(LocalEngine):
        def __init__(self, factory, n):  # type: ignore[no-untyped-def]
            super().__init__(factory, n)
            self.close()  # no pool: the batch on this thread alone

    scenario = load_scenario("forest", duration_s=3.0)
    two = DistributedMPC(scenario.mpc, scenario.formation)
    one = DistributedMPC(scenario.mpc, scenario.formation, engine=OneThread)
    a = simulate(scenario, controller=two)
    threads = list(two.engine._pool._threads)   # created by the first batch's submit
    assert threads and all(t.name.startswith("mpc-admm") for t in threads)
    b = simulate(scenario, controller=one)
    assert one.engine._pool is None
    assert np.array_equal(a.inputs, b.inputs)
    two.close()
    two.close()  # idempotent
    assert two.engine._pool is None and not any(t.is_alive() for t in threads)
