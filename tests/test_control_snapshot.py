"""service.control.snapshot: the tick's one read of the fleet and the vehicles it solves for."""

from dataclasses import dataclass

import numpy as np

from service.control.demand import ControlDemand
from service.control.snapshot import Snapshot, finite3, select, vehicle_usable
from service.mission.plan import build_hold_plan, build_takeoff_plan


@dataclass(frozen=True)
class St:
    sysid: int
    position: tuple | None = (0.0, 0.0, -5.0)
    velocity: tuple | None = (0.0, 0.0, 0.0)
    lost: bool = False
    last_position_time: float | None = None
    fix_age_s: float | None = None


def demand_for(ids, **kw):
    pos = np.array([[0.0, 3.0 * i, -5.0] for i in range(len(ids))])
    plan = build_hold_plan(build_takeoff_plan(tuple(ids), pos, 5.0, 1.0), pos.mean(axis=0))
    return ControlDemand(plan=plan, send=frozenset(ids), **kw)


def test_stale_lost_and_uncontrolled_vehicles_are_left_out_of_the_solve():
    states = {1: St(1, last_position_time=99.9), 2: St(2, last_position_time=99.5),
              3: St(3, lost=True), 4: St(4, position=None), 5: St(5)}
    snap = Snapshot(10.0, 100.0, 2.0, states)     # at time scale 2, 0.5 wall s is 1 s: stale
    sel = select(demand_for([1, 2, 3, 4, 5], controlled=frozenset({1, 2, 3, 4})), snap)
    assert sel.candidates == (1, 2)                # 3 lost, 4 without position, 5 not ours
    assert sel.sysids == (1,) and sel.stale == (2,)


def test_fix_ages_prefer_the_autopilot_stamp_and_positions_skip_the_unknown():
    states = {1: St(1, fix_age_s=0.25, last_position_time=99.0), 2: St(2, last_position_time=99.9),
              3: St(3, position=None)}
    snap = Snapshot(0.0, 100.0, 2.0, states)
    np.testing.assert_allclose(snap.fix_ages((1, 2)), [0.25, 0.2])   # 0.1 wall s at x2
    assert snap.positions().shape == (2, 3)
    np.testing.assert_allclose(snap.states_of((1,)), [[0, 0, -5, 0, 0, 0]])


def test_finite3_refuses_what_must_not_be_flown():
    assert finite3((1, 2, 3)) == (1.0, 2.0, 3.0)
    assert finite3((1, float("nan"), 3)) is None
    assert finite3(None) is None and finite3((1, 2)) is None and finite3("abc") is None
    assert not vehicle_usable(None) and vehicle_usable(St(1))
