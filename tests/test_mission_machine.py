"""service.mission.machine: lifecycle transitions, allowed and refused."""

import pytest

from service.mission.machine import MissionConflict, MissionMachine, MissionState

S = MissionState


def flying() -> MissionMachine:
    m = MissionMachine()
    m.command("start")
    m.event("ready")
    m.event("airborne")
    return m


def test_nominal_lifecycle_to_hold_then_land():
    m = flying()
    assert m.state == S.FLYING
    m.event("reached_hold")
    assert m.state == S.HOLDING
    m.command("land")
    assert m.state == S.LANDING
    m.event("landed")
    assert m.state == S.COMPLETED
    assert "start" in m.allowed() and "pause" not in m.allowed()


def test_pause_resume():
    m = flying()
    m.command("pause")
    assert m.state == S.PAUSED and m.allowed() == ["resume", "abort", "land"]
    m.command("resume")
    assert m.state == S.FLYING


def test_abort_lands_and_ends_aborted():
    m = flying()
    m.command("abort")
    assert m.state == S.LANDING
    m.event("landed")
    assert m.state == S.ABORTED


def test_abort_while_preparing_is_immediate():
    m = MissionMachine()
    m.command("start")
    m.command("abort")
    assert m.state == S.ABORTED


def test_failure_while_preparing_aborts_and_in_flight_lands():
    m = MissionMachine()
    m.command("start")
    m.event("failed", "arming refused")
    assert m.state == S.ABORTED and m.message == "arming refused"
    m = flying()
    m.event("failed", "all lost")
    assert m.state == S.LANDING
    m.event("landed")
    assert m.state == S.ABORTED


@pytest.mark.parametrize(("setup", "command"), [
    ("idle", "pause"), ("idle", "resume"), ("idle", "land"), ("idle", "abort"),
    ("flying", "start"), ("flying", "resume"), ("flying", "set"), ("preparing", "pause"),
])
def test_refused_commands_say_why(setup, command):
    m = MissionMachine() if setup == "idle" else flying()
    if setup == "preparing":
        m = MissionMachine()
        m.command("start")
    before = m.state
    with pytest.raises(MissionConflict, match=f"cannot {command} while {before.value}"):
        m.command(command)
    assert m.state == before


def test_start_needs_a_mission():
    with pytest.raises(MissionConflict, match="no mission"):
        MissionMachine().command("start", has_mission=False)


def test_unexpected_event_is_refused():
    with pytest.raises(MissionConflict):
        MissionMachine().event("airborne")


@pytest.mark.parametrize("state_of", ["preparing", "flying", "paused", "holding", "landing"])
def test_handover_ends_any_active_mission_aborted(state_of):
    m = MissionMachine()
    m.command("start")
    if state_of != "preparing":
        m.event("ready")
        m.event("airborne")
    if state_of == "paused":
        m.command("pause")
    elif state_of == "holding":
        m.event("reached_hold")
    elif state_of == "landing":
        m.command("land")
    m.event("handover", "operator sent hold")
    assert m.state == S.ABORTED and m.message == "operator sent hold"
    assert not m.airborne_control


def test_handover_is_refused_when_no_mission_flies():
    with pytest.raises(MissionConflict):
        MissionMachine().event("handover")
