"""Firmware quirks: PX4 and ArduCopter mode decoding and the commands chosen per autopilot."""

import pytest

from mavlink_bridge import PX4, ArduCopter, Autopilot
from mavlink_bridge.autopilot import px4_custom_mode


@pytest.mark.parametrize(("main", "sub", "name"), [
    (6, 0, "OFFBOARD"), (3, 0, "POSCTL"), (2, 0, "ALTCTL"), (1, 0, "MANUAL"),
    (4, 3, "AUTO.LOITER"), (4, 2, "AUTO.TAKEOFF"), (4, 6, "AUTO.LAND"), (4, 5, "AUTO.RTL"),
    (4, 4, "AUTO.MISSION"), (3, 1, "POSCTL.ORBIT"), (7, 0, "STABILIZED"),
])
def test_px4_mode_names(main: int, sub: int, name: str) -> None:
    assert PX4().mode_name(px4_custom_mode(main, sub), 1) == name


def test_px4_offboard_custom_mode_value() -> None:
    assert px4_custom_mode(6) == 393216 == 0x00060000
    assert PX4().mode_name(0x00060000, 1) == "OFFBOARD"
    assert PX4().mode_name(px4_custom_mode(42), 1) == "PX4(42,0)"


@pytest.mark.parametrize(("num", "name"), [(4, "GUIDED"), (9, "LAND"), (5, "LOITER"),
                                           (17, "BRAKE"), (6, "RTL"), (0, "STABILIZE")])
def test_arducopter_mode_names(num: int, name: str) -> None:
    assert ArduCopter().mode_name(num, 1) == name


def test_chosen_from_heartbeat() -> None:
    assert isinstance(Autopilot.from_heartbeat(12), PX4)
    assert isinstance(Autopilot.from_heartbeat(3), ArduCopter)
    generic = Autopilot.from_heartbeat(0)
    assert generic.name == "unknown" and generic.mode_name(7, 1) == "CUSTOM(7)"
    with pytest.raises(NotImplementedError, match="offboard"):
        generic.offboard()


def test_offboard_mode_test() -> None:
    assert PX4().is_offboard("OFFBOARD") and not PX4().is_offboard("GUIDED")
    assert ArduCopter().is_offboard("GUIDED")
