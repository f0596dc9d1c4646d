"""service.status: health says stopped with no loop, and names lost and suspect vehicles."""

from dataclasses import replace

from fake_station import vehicle_state

from service.status import HEALTH_WINDOW_S, health


def test_no_control_loop_is_stopped_and_lost_or_suspect_vehicles_are_named() -> None:
    v = vehicle_state(1, [0.0, 0.0, -3.0], [0.0, 0.0, 0.0], armed=True, flying=True)
    fleet = {1: v, 2: replace(v, sysid=2, lost=True), 3: replace(v, sysid=3, suspect=True)}
    h = health(None, None, fleet, "idle", None, restarts=0)
    assert h["status"] == "stopped"
    assert h["reasons"] == ["control loop is not running", "vehicle(s) [2] lost",
                            "vehicle(s) [3] suspect (implausible position)"]
    assert h["vehicles"] == {"lost": [2], "suspect": [3]}
    assert h["loop"]["window_s"] == HEALTH_WINDOW_S and not h["loop"]["running"]
    assert h["mission"] == {"state": "idle", "message": None}
