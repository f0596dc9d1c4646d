"""service.operations: direct fleet commands while a mission owns the vehicles."""

import pytest

from service.errors import Conflict
from service.mission.machine import MissionMachine, MissionState
from service.operations import settle_with_mission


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


def mission(state: MissionState) -> Mission:
    return Mission(state)


@pytest.mark.parametrize("command", ["hold", "land"])
def test_whole_fleet_hold_or_land_hands_the_mission_over(command):
    m = mission(MissionState.FLYING)
    settle_with_mission(m, command, [2, 1, 3], [1, 2, 3])
    assert m.state == MissionState.ABORTED
    reason = f"operator sent {command} to the fleet: autopilots in control"
    assert m.handed_over == [reason]


def test_part_of_the_fleet_is_refused_while_flying():
    m = mission(MissionState.FLYING)
    with pytest.raises(Conflict, match="cannot hold part of the fleet while the mission is flying"):
        settle_with_mission(m, "hold", [1], [1, 2, 3])
    assert m.state == MissionState.FLYING and not m.handed_over


@pytest.mark.parametrize("command", ["arm", "disarm", "takeoff"])
@pytest.mark.parametrize("state", [MissionState.PREPARING, MissionState.FLYING,
                                   MissionState.LANDING])
def test_commands_that_would_fight_the_mission_are_refused(command, state):
    m = mission(state)
    with pytest.raises(Conflict, match=f"cannot {command} while the mission is {state.value}"):
        settle_with_mission(m, command, [1, 2], [1, 2])
    assert m.state == state


@pytest.mark.parametrize("state", [MissionState.IDLE, MissionState.COMPLETED,
                                   MissionState.ABORTED])
def test_no_active_mission_lets_every_command_through(state):
    for command in ("arm", "disarm", "takeoff", "hold", "land"):
        m = mission(state)
        settle_with_mission(m, command, [1], [1, 2])
        assert m.state == state and not m.handed_over
