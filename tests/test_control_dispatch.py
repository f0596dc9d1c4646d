"""service.control.dispatch: holds and accelerations out, never a partial or non-finite tick."""

from dataclasses import dataclass

import numpy as np
import pytest

from service.control.decision import Decision
from service.control.demand import ControlDemand
from service.control.dispatch import TickError, send_holds, send_inputs
from service.control.snapshot import Snapshot
from service.control.start import Start, StartState


@dataclass(frozen=True)
class St:
    sysid: int
    position: tuple = (0.0, 0.0, -5.0)
    velocity: tuple = (0.0, 0.0, 0.0)
    lost: bool = False


class Fleet:
    def __init__(self, refuse=()):
        self.refuse = set(refuse)
        self.sent, self.holds = [], []

    def snapshot(self):
        return {}

    def send_acceleration(self, sysid, accel):
        if sysid in self.refuse:
            raise KeyError(f"vehicle {sysid} gone")
        self.sent.append((sysid, accel))

    def send_position_hold(self, sysid, pos):
        if sysid in self.refuse:
            raise KeyError(f"vehicle {sysid} has no origin")
        self.holds.append((sysid, pos))


SNAP = Snapshot(0.0, 0.0, 1.0, {1: St(1), 2: St(2), 3: St(3)})
START = Start(np.zeros((3, 6)), np.zeros((3, 6)), np.zeros((3, 6)), 0.0, [0.0] * 3)


def send(fleet, inputs, demand, shadow=False):
    events, recorded = [], []
    out = send_inputs(fleet, Decision(np.array(inputs, float), None, "brake", "x"), (1, 2, 3),
                      demand, shadow=shadow, snap=SNAP, start=START, models=None,
                      a_command_max=6.0, on_event=lambda *e: events.append(e),
                      record=lambda s, u: recorded.append(s))
    return out, events, recorded


def test_only_the_demands_vehicles_get_setpoints_and_a_gone_one_is_skipped():
    fleet = Fleet(refuse={2})
    out, events, recorded = send(fleet, [[1, 0, 0], [2, 0, 0], [3, 0, 0]],
                                 ControlDemand(send=frozenset({1, 2})))
    assert fleet.sent == [(1, (1.0, 0.0, 0.0))]
    assert set(out.inputs) == {1, 2, 3} and set(out.sent) == {1}
    assert set(out.flown) == {1, 2} and recorded == [1]     # 2 was flown, not received
    assert events[0][0] == "fallback" and "vehicle 2" in events[0][1]


def test_a_non_finite_input_stops_the_whole_tick_before_anything_is_sent():
    fleet = Fleet()
    with pytest.raises(TickError, match=r"vehicle\(s\) \[3\]"):
        send(fleet, [[1, 0, 0], [2, 0, 0], [np.nan, 0, 0]],
             ControlDemand(send=frozenset({1, 2, 3})))
    assert fleet.sent == []


def test_shadow_mode_computes_and_records_but_sends_nothing():
    fleet = Fleet()
    out, _, recorded = send(fleet, np.zeros((3, 3)), ControlDemand(), shadow=True)
    assert fleet.sent == [] and out.sent == {} and recorded == [1, 2, 3]


def test_holds_hand_the_vehicle_to_the_autopilot_and_refuse_non_finite_targets():
    fleet = Fleet(refuse={2})
    start = StartState()
    start.commands.record(1, 0.0, (1.0, 0.0, 0.0))
    events = []
    send_holds(fleet, ControlDemand(hold={1: (0.0, 0.0, -5.0), 2: (1.0, 1.0, -5.0)}), start,
               lambda *e: events.append(e))
    assert fleet.holds == [(1, (0.0, 0.0, -5.0))] and start.commands.commands(1) == []
    assert len(events) == 1 and "vehicle 2" in events[0][1]
    with pytest.raises(TickError, match="non-finite hold"):
        send_holds(fleet, ControlDemand(hold={1: (0.0, np.inf, -5.0)}), start, lambda *e: None)
