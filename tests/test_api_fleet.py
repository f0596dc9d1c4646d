"""service.api.fleet: direct fleet commands while a mission owns the vehicles."""

from types import SimpleNamespace

import pytest

from service.api.fleet import _settle_with_mission
from service.errors import Conflict
from service.mission.machine import MissionMachine, MissionState


class Mission:
    """The part of MissionDriver the fleet endpoint uses."""

    def __init__(self, state: MissionState) -> None:
        self.machine = MissionMachine()
        self.machine.state = state
        self.handed_over: list[str] = []

    @property
    def state(self) -> MissionState:
        return self.machine.state

    def hand_over(self, reason: str) -> None:
        self.handed_over.append(reason)
        self.machine.event("handover", reason)


def runtime(state: MissionState) -> SimpleNamespace:
    return SimpleNamespace(mission=Mission(state))


@pytest.mark.parametrize("command", ["hold", "land"])
def test_whole_fleet_hold_or_land_hands_the_mission_over(command):
    rt = runtime(MissionState.FLYING)
    _settle_with_mission(rt, command, [2, 1, 3], [1, 2, 3])
    assert rt.mission.state == MissionState.ABORTED
    reason = f"operator sent {command} to the fleet: autopilots in control"
    assert rt.mission.handed_over == [reason]


def test_part_of_the_fleet_is_refused_while_flying():
    rt = runtime(MissionState.FLYING)
    with pytest.raises(Conflict, match="cannot hold part of the fleet while the mission is flying"):
        _settle_with_mission(rt, "hold", [1], [1, 2, 3])
    assert rt.mission.state == MissionState.FLYING and not rt.mission.handed_over


@pytest.mark.parametrize("command", ["arm", "disarm", "takeoff"])
@pytest.mark.parametrize("state", [MissionState.PREPARING, MissionState.FLYING,
                                   MissionState.LANDING])
def test_commands_that_would_fight_the_mission_are_refused(command, state):
    rt = runtime(state)
    with pytest.raises(Conflict, match=f"cannot {command} while the mission is {state.value}"):
        _settle_with_mission(rt, command, [1, 2], [1, 2])
    assert rt.mission.state == state


@pytest.mark.parametrize("state", [MissionState.IDLE, MissionState.COMPLETED,
                                   MissionState.ABORTED])
def test_no_active_mission_lets_every_command_through(state):
    for command in ("arm", "disarm", "takeoff", "hold", "land"):
        rt = runtime(state)
        _settle_with_mission(rt, command, [1], [1, 2])
        assert rt.mission.state == state and not rt.mission.handed_over
