"""service.mission.supervision: which vehicles the mission still flies, and the others."""

import time
from dataclasses import dataclass, replace

from service.mission.supervision import Supervisor, in_offboard, waiting_for


@dataclass(frozen=True)
class V:
    sysid: int
    autopilot: str = "px4"
    mode: str = "OFFBOARD"
    lost: bool = False
    position: tuple | None = (0.0, 0.0, -5.0)
    velocity: tuple | None = (1.0, 0.0, 0.0)
    local_offset: tuple | None = (0.0, 0.0, 0.0)
    last_position_time: float = 0.0


def make():
    events = []
    sup = Supervisor(lambda kind, msg, level, v: events.append((kind, v, msg)), grace_s=3.0)
    return sup, events


def test_modes_per_autopilot():
    assert in_offboard(V(1)) and not in_offboard(V(1, mode="AUTO.LOITER"))
    assert in_offboard(V(1, "ardupilot", "GUIDED")) and not in_offboard(V(1, "ardupilot",
                                                                           "OFFBOARD"))


def test_waiting_for_names_the_missing_frame():
    assert waiting_for(V(1)) is None
    assert "local frame origin" in waiting_for(V(1, local_offset=None))
    assert "position" in waiting_for(V(1, position=None))
    assert waiting_for(V(1, lost=True)) == "link lost"


def test_release_on_mode_change_after_confirmation_and_on_link_loss():
    sup, events = make()
    snap = {1: V(1), 2: V(2), 3: V(3, mode="POSCTL")}
    for s in snap:
        sup.engage(s, 0.0)
    assert sup.update(snap, 0.5) == {1, 2, 3}          # 3: heartbeat not caught up yet
    snap[1] = replace(snap[1], mode="AUTO.LOITER")      # failsafe
    snap[2] = replace(snap[2], lost=True)
    assert sup.update(snap, 1.0) == {3}
    assert "left OFFBOARD (now AUTO.LOITER)" in sup.released[1]
    assert sup.released[2] == "link lost"
    assert sup.update(snap, 4.0) == frozenset()         # 3 never got there within the grace
    assert [k for k, _, _ in events] == ["vehicle_released"] * 3
    sup.engage(1, 5.0)
    assert 1 not in sup.released and 1 in sup.engaged


def test_everyone_not_flown_is_a_moving_obstacle_at_its_reported_state():
    sup, _ = make()
    now = time.monotonic()
    snap = {1: V(1, last_position_time=now), 2: V(2, mode="AUTO.LOITER", last_position_time=now),
            9: V(9, position=(3.0, 0.0, -5.0), last_position_time=now - 0.5),
            7: V(7, lost=True)}
    sup.engage(1, 0.0)
    sup.engage(2, 0.0)
    flown = sup.update(snap, 0.0)
    sup.update(snap, 10.0)
    flown = sup.update(snap, 10.0)
    obs = {o.sysid: o for o in sup.obstacles(snap, flown, 0.8, 10.0, time_scale=1.0)}
    assert set(obs) == {2, 9}                           # released and foreign; not lost 7
    assert obs[2].id == "released-2" and obs[9].id == "vehicle-9"
    assert obs[9].source == "vehicle" and obs[9].velocity == (1.0, 0.0)
    # Moved on by its 0.5 s of age, radius grown by what that age could hide.
    assert obs[9].center[0] > 3.0 and obs[9].radius > obs[2].radius >= 0.8
    assert obs[9].z_min < -5.0 < obs[9].z_max
