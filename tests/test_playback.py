"""service.playback: the replay slot refuses what it cannot do, and switches the loop's fleet
to the replay's bridge and back."""

import pytest
from fake_station import write_recording

from mavlink_bridge.tasks import TaskSupervisor
from service.errors import Conflict, InvalidField
from service.playback import Playback


def playback(tmp_path, *, busy=None, running=None, switches=None, watched=None) -> Playback:
    return Playback(tmp_path, running, TaskSupervisor("test"),
                    emit=lambda *a, **k: None, busy=lambda: busy,
                    on_switch=(switches if switches is not None else []).append,
                    watch=(watched if watched is not None else []).append)


async def test_nothing_to_control_without_a_replay(tmp_path) -> None:
    slot = playback(tmp_path)
    assert slot.status() == {"active": False} and slot.bridge is None and slot.plan is None
    assert slot.demand(0.0, {}) is None
    for call in (lambda: slot.set_speed(2.0), lambda: slot.seek(1.0)):
        with pytest.raises(Conflict, match="no replay is running"):
            call()
    with pytest.raises(Conflict, match="no replay is running"):
        await slot.command("pause")


async def test_a_replay_is_refused_while_busy_of_the_running_session_or_not_a_tlog(
        tmp_path) -> None:
    tlog = write_recording(tmp_path)
    with pytest.raises(Conflict, match="mission is flying"):
        await playback(tmp_path, busy="cannot replay while the mission is flying").start(
            tlog.name, 1.0, False)
    with pytest.raises(Conflict, match="recording of the running session"):
        await playback(tmp_path, running=tlog).start(tlog.name, 1.0, False)
    (tmp_path / "empty.tlog").write_bytes(b"")
    with pytest.raises(InvalidField) as err:
        await playback(tmp_path).start("empty.tlog", 1.0, False)
    assert err.value.field == "name"


async def test_start_switches_the_fleet_to_the_replay_and_stop_switches_back(tmp_path) -> None:
    tlog = write_recording(tmp_path)
    switches, watched = [], []
    slot = playback(tmp_path, switches=switches, watched=watched)
    status = await slot.start(tlog.name, 1.0, True)
    try:
        assert status["active"] and status["name"] == tlog.name and status["shadow"]
        assert switches == [slot.bridge] and watched == [slot.bridge]
        with pytest.raises(Conflict, match="already running"):
            await slot.start(tlog.name, 1.0, False)
        assert slot.set_speed(4.0)["speed"] == 4.0
        assert (await slot.command("pause"))["paused"]
    finally:
        await slot.command("stop")
    assert switches[-1] is None and slot.status() == {"active": False}
    await slot.tasks.close()
