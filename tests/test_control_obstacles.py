"""service.control.obstacles: the sensing query costs what is near, not what is stored."""

import asyncio

import numpy as np
import pytest

from service.control.obstacles import (
    LostVehicles,
    ObstacleRecord,
    ObstacleStore,
    vehicle_footprint,
)
from service.errors import Conflict
from service.mpc import Cylinder, ObstacleError, clearance

FLEET = np.array([[0.0, 0.0, -10.0], [2.0, 0.0, -10.0], [0.0, 2.0, -10.0], [2.0, 2.0, -10.0]])
SENSING_M = 12.0


def far_store(n: int = 10_000, seed: int = 1) -> ObstacleStore:
    """``n`` obstacles on a ring about 1 km from the fleet, some moving, some prisms."""
    rng = np.random.default_rng(seed)
    store = ObstacleStore()
    for i in range(n):
        a = rng.uniform(0, 2 * np.pi)
        c = 1000.0 * np.array([np.cos(a), np.sin(a)]) + rng.normal(0, 20, 2)
        v = tuple(rng.uniform(-2, 2, 2)) if i % 3 == 0 else (0.0, 0.0)
        if i % 5 == 0:
            verts = tuple(map(tuple, c + np.array([[0, 0], [3, 0], [0, 3]])))
            store.add(ObstacleRecord("", "prism", vertices=verts, velocity=v), 0.0)
        else:
            store.add(ObstacleRecord("", "cylinder", center=tuple(c), radius=2.0, velocity=v),
                      0.0)
    return store


def brute_force(store: ObstacleStore, now: float, positions, range_m: float) -> set[str]:
    return {r.id for r in store.list(now)
            if float(np.min(clearance(r.to_mpc(), positions))) <= range_m}


def test_ten_thousand_far_obstacles_are_not_examined():
    store = far_store()
    store.add(ObstacleRecord("pillar", "cylinder", center=(8.0, 1.0), radius=0.6), 0.0)
    store.add(ObstacleRecord("block", "prism", vertices=((14, -2), (16, -2), (16, 2), (14, 2))),
              0.0)
    # 40 m out, closing at 5 m/s: beyond sensing range now, within it 6 s later.
    store.add(ObstacleRecord("crosser", "cylinder", center=(42.0, 1.0), radius=1.0,
                             velocity=(-5.0, 0.0)), 0.0)
    store.rebuild(0.0)
    assert len(store) == 10_003

    near = store.near(0.0, FLEET, SENSING_M)
    assert {r.id for r in near} == {"pillar", "block"}
    assert store.last_examined <= 10            # not 10,003
    later = store.near(6.0, FLEET, SENSING_M)
    assert {r.id for r in later} == {"pillar", "block", "crosser"}
    assert next(r for r in later if r.id == "crosser").center == pytest.approx((12.0, 1.0))
    assert store.last_examined <= 10


def test_changes_since_the_index_are_seen_without_a_rebuild():
    store = far_store(2_000)
    store.add(ObstacleRecord("pillar", "cylinder", center=(8.0, 1.0), radius=0.6), 0.0)
    store.rebuild(0.0)
    version = store.index.version
    new = store.add(ObstacleRecord("", "cylinder", center=(5.0, 5.0), radius=1.0), 1.0)
    far_id = next(r.id for r in store.list(0.0) if r.id.startswith("obs-") and r.id != new.id)
    store.put(far_id, ObstacleRecord("", "cylinder", center=(-6.0, 0.0), radius=1.0), 1.0)
    store.delete("pillar")
    assert store.index.version == version       # nothing rebuilt ...
    ids = {r.id for r in store.near(1.0, FLEET, SENSING_M)}
    assert ids == {new.id, far_id}              # ... and every change is seen
    assert store.last_examined <= 10


def test_query_matches_brute_force_over_time():
    rng = np.random.default_rng(7)
    store = ObstacleStore()
    for _ in range(400):
        c = tuple(rng.uniform(-80, 80, 2))
        v = tuple(rng.uniform(-8, 8, 2))
        z = (None, None) if rng.random() < 0.5 else (-12.0, -8.0 + 4 * rng.random())
        store.add(ObstacleRecord("", "cylinder", center=c, radius=float(rng.uniform(0.3, 6)),
                                 velocity=v, z_min=z[0], z_max=z[1]), 0.0)
    # One huge and one very fast obstacle (kept out of the tree, still found). The dart flies
    # at the store's speed bound (100 m/s) and meets the fleet at t = 10 s.
    store.add(ObstacleRecord("wall", "cylinder", center=(500.0, 0.0), radius=495.0), 0.0)
    store.add(ObstacleRecord("dart", "cylinder", center=(-970.0, 0.0), radius=1.0,
                             velocity=(100.0, 0.0)), 0.0)
    store.rebuild(0.0)
    assert {r.id for r in store.index.always} == {"wall", "dart"}
    for t in (0.0, 0.5, 3.0, 9.7, 10.0):
        pos = FLEET + np.array([3.0 * t, 0.0, 0.0])
        assert {r.id for r in store.near(t, pos, SENSING_M)} == brute_force(
            store, t, pos, SENSING_M)
    assert "dart" in brute_force(store, 10.0, FLEET + np.array([30.0, 0.0, 0.0]), SENSING_M)


def test_a_malformed_record_is_an_error_not_a_silent_skip():
    store = far_store(100)
    # What a store without edge validation held (a scenario's obstacles are stored as given).
    store.load_scenario((Cylinder(id="obs-bad", center=(700.0, 700.0), radius=1.0,
                                  velocity=(1e308, 0.0)),))
    with pytest.raises(ObstacleError):
        store.near(5.0, FLEET, SENSING_M)
    store.rebuild(5.0)
    assert "obs-bad" in {r.id for r in store.index.always}      # not finite: never in the tree
    with pytest.raises(ObstacleError):
        store.near(5.0, FLEET, SENSING_M)


def test_index_records_moving_obstacles_where_they_are_at_its_reference_time():
    store = ObstacleStore()
    store.add(ObstacleRecord("m", "cylinder", center=(0.0, 0.0), radius=1.0,
                             velocity=(1.0, 0.0)), 0.0)
    idx = store.rebuild(10.0)
    np.testing.assert_allclose(idx.tree.data[0], [10.0, 0.0])


async def test_maintain_rebuilds_after_changes_and_rebases_moving_ones():
    clock = {"t": 0.0}
    store = far_store(1_000)
    store.add(ObstacleRecord("mover", "cylinder", center=(0.0, 50.0), radius=1.0,
                             velocity=(0.0, -4.0)), 0.0)
    task = asyncio.ensure_future(store.maintain(lambda: clock["t"]))
    try:
        for _ in range(200):
            if store.index.version == store.version:
                break
            await asyncio.sleep(0.02)
        assert store.index.version == store.version and len(store.index.records) == 1_001
        clock["t"] = 10.0                      # the mover has gone 40 m: rebased, not widened
        for _ in range(200):
            if store.index.t_ref == 10.0:
                break
            await asyncio.sleep(0.02)
        assert store.index.t_ref == 10.0
        assert {r.id for r in store.near(10.0, FLEET, SENSING_M)} == {"mover"}
        assert store.last_examined <= 5
    finally:
        task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def test_maintain_ends_on_a_cancel_that_lands_with_a_change():
    """The service stops while an obstacle is being added: one cancel ends the maintainer
    (Python 3.11's wait_for dropped a cancel that landed with the change event)."""
    store = ObstacleStore()
    task = asyncio.ensure_future(store.maintain(lambda: 0.0))
    for _ in range(5):
        await asyncio.sleep(0)          # parked on its wait for a change
    store.add(ObstacleRecord("late", "cylinder", center=(0.0, 0.0), radius=1.0), 0.0)
    task.cancel()
    await asyncio.wait([task], timeout=5.0)
    assert task.cancelled()


class Silent:
    """The part of a VehicleState the lost-vehicle policy reads."""

    def __init__(self, position, velocity, last_position_time) -> None:
        self.position, self.velocity = position, velocity
        self.last_position_time = last_position_time


def lost_policy(store: ObstacleStore, wall: float = 100.0) -> LostVehicles:
    return LostVehicles(store, safety=lambda: (0.3, 0.2), now=lambda: 50.0, coast_s=1.0,
                        time_scale=2.0, wall=lambda: wall)


def test_a_lost_vehicle_is_an_obstacle_from_when_it_was_last_seen_until_it_is_back() -> None:
    store = ObstacleStore()
    policy = lost_policy(store)
    rec = policy.lost(3, Silent((10.0, 0.0, -5.0), (2.0, 0.0, 0.0), last_position_time=99.0))
    assert rec is not None and rec.source == "lost_vehicle" and rec.sysid == 3
    # seen 1 wall s ago at time scale 2: 2 service s before now
    assert rec.t_set == pytest.approx(48.0)
    # two bodies and the margin, plus half the coasting distance; centred halfway along it
    assert vehicle_footprint(0.3, 0.2) == pytest.approx(0.8)
    assert rec.radius == pytest.approx(0.8 + 0.5 * 1.0 * 2.0)
    assert rec.center == pytest.approx((11.0, 0.0))
    assert store.lost_sysids() == {3}
    assert policy.regained(3) and not policy.regained(3)
    assert len(store) == 0


def test_a_vehicle_that_never_reported_a_position_is_not_an_obstacle() -> None:
    store = ObstacleStore()
    assert lost_policy(store).lost(4, Silent(None, None, 0.0)) is None
    assert lost_policy(store).lost(4, None) is None
    assert len(store) == 0


def test_a_lost_vehicle_cannot_be_removed_while_the_mission_flies() -> None:
    store = ObstacleStore()
    policy = lost_policy(store)
    rec = policy.lost(2, Silent((0.0, 0.0, -5.0), None, 100.0))
    assert rec is not None
    with pytest.raises(Conflict, match="lost vehicle: it cannot be removed while flying"):
        policy.check_removable(rec.id, flying=True)
    policy.check_removable(rec.id, flying=False)


def test_inflated_grows_cylinders_and_prisms_by_the_margin_all_round() -> None:
    from service.control.obstacles import inflated
    from service.mpc import Cylinder, Prism

    square = Prism(id="p", vertices=((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)),
                   z_max=-2.0)
    grown = inflated(square, 0.3)
    probes = np.array([[3.0, 0.5, -5.0], [1.0, -0.5, -5.0], [2.5, 1.5, -5.0]])
    before = np.asarray(clearance(square, probes), float)
    after = np.asarray(clearance(grown, probes), float)
    # Edges move out by exactly the margin; a mitred corner by at least it.
    assert after[:2] == pytest.approx(before[:2] - 0.3)
    assert after[2] <= before[2] - 0.3 + 1e-9
    assert grown.z_max == pytest.approx(-1.7)
    assert np.asarray(clearance(grown, np.array([[1.0, 0.5, -1.8]])), float)[0] < 0.0
    c = inflated(Cylinder(id="c", center=(1.0, 1.0), radius=0.5), 0.2)
    assert c.radius == pytest.approx(0.7) and c.center == (1.0, 1.0)
    assert inflated(square, 0.0) is square and inflated(square, float("nan")) is square
