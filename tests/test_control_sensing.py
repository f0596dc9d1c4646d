"""service.control.sensing: the tick's obstacles, converted and sensed once."""

from dataclasses import dataclass

import numpy as np

import service.control.sensing as sensing
from service.control.demand import ControlDemand
from service.control.obstacles import ObstacleRecord, ObstacleStore
from service.control.snapshot import Selection, Snapshot
from service.mpc import AvoidanceParams

PARAMS = AvoidanceParams(sensing_range=5.0, r_drone=0.3, margin=0.2)


@dataclass(frozen=True)
class St:
    sysid: int
    position: tuple = (0.0, 0.0, -5.0)
    velocity: tuple = (1.0, 0.0, 0.0)
    lost: bool = False
    last_position_time: float | None = None


def records(*centres):
    return [ObstacleRecord(f"o{i}", "cylinder", center=c, radius=0.5)
            for i, c in enumerate(centres)]


def test_only_obstacles_in_sensing_range_are_solved_around_and_each_clearance_is_computed_once(
        monkeypatch):
    recs = records((3.0, 0.0), (20.0, 0.0), (0.6, 0.0))   # near, beyond range, too close
    geometry = sensing.converted(recs)
    calls = []
    real = sensing.clearance

    def counted(obs, pos):
        calls.append(obs.id)
        return real(obs, pos)

    monkeypatch.setattr(sensing, "clearance", counted)
    out = sensing.for_solve(recs, geometry, 0.0, 0.0, np.array([[0.0, 0.0, -5.0]]), PARAMS, {})
    assert [o.id for o in out.visible] == ["o0", "o2"]
    assert sorted(calls) == ["o0", "o1", "o2"]           # once each (recovery reuses them)
    assert len(out.notes) == 1 and "o2" in out.notes[0] and "o2" in out.cuts
    assert out.visible[1].radius < 0.5                    # cut back behind the drone


def test_a_lead_moves_the_obstacles_to_when_the_setpoints_act():
    recs = [ObstacleRecord("m", "cylinder", center=(8.0, 0.0), radius=0.5, velocity=(-10.0, 0.0))]
    geometry = sensing.converted(recs)
    pos = np.array([[0.0, 0.0, -5.0]])
    assert sensing.for_solve(recs, geometry, 0.0, 0.0, pos, PARAMS, {}).visible == ()
    moved = sensing.for_solve(recs, geometry, 0.0, 0.3, pos, PARAMS, {}).visible
    assert len(moved) == 1 and moved[0].center[0] == 5.0


def test_gather_adds_the_demands_vehicles_and_the_stale_ones_and_scores_neither():
    store = ObstacleStore()
    store.add(records((2.0, 0.0))[0], 0.0)
    store.rebuild(0.0)
    foreign = ObstacleRecord("v9", "cylinder", center=(0.0, 4.0), radius=0.8, source="vehicle")
    snap = Snapshot(1.0, 100.0, 1.0, {1: St(1), 2: St(2, (0.0, 3.0, -5.0),
                                                       last_position_time=99.0)})
    got = sensing.gather(store, ControlDemand(obstacles=(foreign,)), snap,
                         Selection((1, 2), (1,)), PARAMS)
    assert [r.id for r in got] == ["o0", "v9", "lost-2"]
    stale = got[2]
    # Coasted on from its fix 1 s ago (1 m/s), no farther than at full speed.
    assert stale.center[1] == 3.0 and 0.0 < stale.center[0] <= 1.0
    assert [g.id for g in sensing.scored(got, sensing.converted(got))] == ["o0"]
