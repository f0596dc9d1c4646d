"""Leaving rows out of the distributed MPC (service.mpc.distributed.corridor): the reachable box
of a vehicle's plans, the rows it proves can never bind, and the Delaunay test computed only
where it can matter. Each dropped row is checked against random plans with inputs in the box."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.mpc.distributed.controller import KEEP_PAIR_DEG
from service.mpc.distributed.corridor import (
    cell_neighbours,
    cell_rows,
    pair_halfspaces,
    pair_rows_binding,
    pair_rows_reachable,
    possibly_binding,
    reach_box,
)
from service.mpc.model import double_integrator


def _model(rng: np.random.Generator, dt: float, identified: bool) -> tuple[np.ndarray, np.ndarray]:
    """The double integrator, or an identified-looking one: drag, lag and cross-coupling."""
    a, b = double_integrator(dt)
    if identified:
        a = a + rng.normal(0.0, 0.02, (6, 6)) * np.kron(np.ones((2, 2)), np.eye(3) + 0.2)
        b = b * rng.uniform(0.6, 1.2, (6, 1)) + rng.normal(0.0, 0.002, (6, 3))
    return a, b


def _plans(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, x0: np.ndarray,
           a_max: float, k: int, count: int) -> np.ndarray:
    """Positions (count, K, 3) of plans from x0 whose inputs are in the box: random, bang-bang
    and held after a random control horizon."""
    u = rng.uniform(-a_max, a_max, (count, k, 3))
    bang = rng.random(count) < 0.5
    u[bang] = a_max * np.sign(u[bang])
    for p in range(count):
        c = int(rng.integers(1, k + 1))
        u[p, c:] = u[p, c - 1]
    x = np.empty((count, k + 1, 6))
    x[:, 0] = x0
    for s in range(k):
        x[:, s + 1] = x[:, s] @ a.T + u[:, s] @ b.T
    return x[:, 1:, :3]


def _propagate(a: np.ndarray, b: np.ndarray, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
    x = np.empty((u.shape[0] + 1, 6))
    x[0] = x0
    for s in range(u.shape[0]):
        x[s + 1] = a @ x[s] + b @ u[s]
    return x


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 20), dt=st.sampled_from([0.05, 0.1]),
       a_max=st.floats(0.5, 6.0), identified=st.booleans())
def test_a_row_the_reach_test_drops_holds_for_every_plan_in_the_box(
        seed, k, dt, a_max, identified) -> None:
    rng = np.random.default_rng(seed)
    a, b = _model(rng, dt, identified)
    x0 = np.concatenate([rng.uniform(-5.0, 5.0, 3), rng.uniform(-4.0, 4.0, 3)])
    phi, rho = reach_box(a, b, k)
    centre = phi @ x0  # (K, 3)
    radius = a_max * rho
    plans = _plans(rng, a, b, x0, a_max, k, 300)
    # Every plan lies in the box, and bang-bang plans reach its faces (the box is not loose).
    dev = np.abs(plans - centre)
    assert np.all(dev <= radius + 1e-9)
    if not identified:
        np.testing.assert_allclose(radius, a_max * (dt * np.arange(1, k + 1)[:, None]) ** 2 / 2
                                   * np.ones(3))
        corner = _propagate(a, b, x0, np.full((k, 3), a_max))[1:, :3]
        np.testing.assert_allclose(corner - centre, radius, rtol=1e-9, atol=1e-12)
    # Random rows a . x(s) >= lo around the reachable range: a dropped row never binds.
    rows = 64
    coef = rng.normal(size=(rows, k, 3))
    coef /= np.linalg.norm(coef, axis=-1, keepdims=True)
    reach = np.einsum("rka,ka->rk", np.abs(coef), radius)
    low = (np.einsum("rka,ka->rk", coef, centre)
           - reach * rng.uniform(0.5, 1.5, (rows, k)))
    may = possibly_binding(coef, low, np.broadcast_to(centre, (rows, k, 3)),
                           np.broadcast_to(radius, (rows, k, 3)))
    assert may.any() and not may.all()
    value = np.einsum("rka,pka->prk", coef, plans)
    assert np.all(value[:, ~may] >= low[~may] - 1e-9)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 12), k=st.integers(1, 20),
       spread=st.floats(0.5, 12.0), keep=st.booleans())
def test_pair_rows_left_out_hold_for_every_plan_in_the_box(seed, n, k, spread, keep) -> None:
    """Both tests of the coordinator, the cheap one before the normals (any normal within
    KEEP_PAIR_DEG of the fresh one) and the exact one with the normals flown, only leave out
    rows that no plan with inputs in the box violates at that end."""
    rng = np.random.default_rng(seed)
    dt, a_max, sep = 0.1, 3.0, 1.1
    a, b = double_integrator(dt)
    x0 = np.concatenate([rng.uniform(-spread, spread, (n, 3)),
                         rng.uniform(-3.0, 3.0, (n, 3))], axis=1)
    guess = rng.uniform(-a_max, a_max, (n, k, 3)) * rng.uniform(0.0, 1.5)
    pred = np.stack([_propagate(a, b, x0[v], guess[v])[1:, :3] for v in range(n)], axis=1)
    phi, rho = reach_box(a, b, k)
    centre = np.einsum("kaj,nj->kna", phi, x0)
    radius = np.broadcast_to(a_max * rho[:, None], (k, n, 3))
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    fresh, _ = pair_halfspaces(pred[:, pairs[:, 0]].swapaxes(0, 1).reshape(-1, 3),
                               pred[:, pairs[:, 1]].swapaxes(0, 1).reshape(-1, 3), sep)
    normals = fresh.reshape(len(pairs), k, 3)
    if keep:  # a kept normal: the fresh one turned by up to KEEP_PAIR_DEG
        tilt = rng.normal(size=normals.shape)
        tilt -= np.einsum("pka,pka->pk", tilt, normals)[..., None] * normals
        tilt /= np.maximum(np.linalg.norm(tilt, axis=-1, keepdims=True), 1e-12)
        angle = np.radians(KEEP_PAIR_DEG) * rng.uniform(0.0, 1.0, normals.shape[:2])[..., None]
        normals = np.cos(angle) * normals + np.sin(angle) * tilt
    cheap = pair_rows_reachable(pred, centre, radius, pairs, sep, KEEP_PAIR_DEG)
    exact = pair_rows_binding(normals, pred, centre, radius, pairs, sep)
    assert not np.any(exact.any(axis=2) & ~cheap)  # the cheap test only ever says more
    i, j = pairs[:, 0], pairs[:, 1]
    h = 0.5 * np.einsum("pka,kpa->pk", normals, pred[:, i] + pred[:, j]) - 0.5 * sep
    for v in range(n):
        plans = _plans(rng, a, b, x0[v], a_max, k, 40)  # (M, K, 3)
        for end, mine in ((0, i == v), (1, j == v)):
            sign = 1.0 if end == 0 else -1.0
            rhs = h if end == 0 else -h - sep  # i: n . x <= h, j: -n . x <= -h - d
            value = sign * np.einsum("pka,mka->mpk", normals[mine], plans)
            dropped = ~exact[mine, :, end]
            assert np.all(value[:, dropped] <= rhs[mine][dropped] + 1e-9)
            dropped = ~cheap[mine]
            assert np.all(value[:, dropped] <= rhs[mine][dropped] + 1e-9)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 30), steps=st.integers(1, 4),
       flatness=st.sampled_from([1.0, 1e-2, 0.0]), density=st.floats(0.0, 1.0))
def test_cell_rows_are_the_cell_neighbours_where_wanted(seed, n, steps, flatness,
                                                        density) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-10.0, 10.0, (steps, n, 3)) * np.array([1.0, 1.0, flatness])
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    wanted = rng.random((len(pairs), steps)) < density
    got = cell_rows(pos, pairs, wanted)
    cells = cell_neighbours(pos)[:, pairs[:, 0], pairs[:, 1]].T  # (P, S)
    assert not np.any(got & ~wanted)
    assert np.array_equal(got[wanted], cells[wanted])


def test_a_step_whose_wanted_pairs_are_gabriel_edges_is_not_triangulated(monkeypatch) -> None:
    """Nearest neighbours are Gabriel edges, hence Delaunay edges: no Qhull call for them."""
    import service.mpc.distributed.corridor as corridor

    calls: list[int] = []
    real = corridor._delaunay_codes

    def counting(p: np.ndarray) -> np.ndarray | None:
        calls.append(len(p))
        return real(p)

    monkeypatch.setattr(corridor, "_delaunay_codes", counting)
    rng = np.random.default_rng(5)
    grid = np.array([(3.0 * x, 3.0 * y, 0.0) for x in range(6) for y in range(6)])
    pos = (grid + rng.normal(0.0, 0.05, grid.shape))[None]
    pairs = np.array([(i, j) for i in range(36) for j in range(i + 1, 36)])
    dist = np.linalg.norm(pos[0, pairs[:, 0]] - pos[0, pairs[:, 1]], axis=1)
    side = np.abs(dist - 3.0) < 0.5  # the grid's sides; its diagonals are cocircular
    got = cell_rows(pos, pairs, side[:, None])
    assert not calls and got[side].all()
    cell_rows(pos, pairs, (dist < 4.5)[:, None])  # diagonals too: those need Qhull
    assert calls == [36]


def test_the_rows_a_flight_leaves_out_as_unbinding_hold_for_the_plans_flown() -> None:
    """End to end (swarm64's grid, the coordinator and the agents): wherever a sent neighbour's
    row is left out at a step at which the pair shapes a buffered Voronoi cell - so only the
    reach test can have dropped it - the plan the vehicle flies satisfies that row, and so do the
    eight plans at full acceleration along every diagonal (the corners of the reachable box)."""
    from engine_doubles import WrappedEngine

    from service.mpc.distributed import DistributedMPC, required_separation
    from service.scenario import load_scenario
    from service.simulation import simulate

    seen: list[tuple[list, list]] = []

    class Recording(WrappedEngine):
        name = "recording"

        def solve(self, ticks):
            plans = self.inner.solve(ticks)
            seen.append((list(ticks), list(plans)))
            return plans

    scenario = load_scenario("swarm64", duration_s=2.0)
    simulate(scenario, controller=DistributedMPC(scenario.mpc, scenario.formation,
                                                 engine=Recording))
    cfg = scenario.mpc
    d = required_separation(cfg)
    a, b = double_integrator(cfg.dt)
    signs = np.array(np.meshgrid([-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0])).reshape(3, -1).T
    checked = 0
    for ticks, plans in seen[1:]:
        by_index = {p.index: p for p in plans}
        guess = np.stack([t.guess_x for t in sorted(ticks, key=lambda t: t.index)], axis=1)
        cells = cell_neighbours(guess[1:, :, :3])
        for t in ticks:
            corners = [_propagate(a, b, t.x0, np.tile(sign * cfg.limits.a_max,
                                                      (cfg.horizon, 1)))[1:, :3]
                       for sign in signs]
            x = np.stack([by_index[t.index].x[1:, :3], *corners])  # (9, K, 3)
            for j, n, x_j, rows in zip(t.neighbours, t.neighbour_n, t.neighbour_x,
                                       t.neighbour_rows, strict=True):
                h = 0.5 * np.einsum("ka,ka->k", n, t.guess_x[1:, :3] + x_j[1:]) - 0.5 * d
                dropped = ~rows & cells[:, t.index, j]
                assert np.all(np.einsum("ka,mka->mk", n, x)[:, dropped] <= h[dropped] + 1e-9)
                checked += int(dropped.sum())
    assert checked > 1000
