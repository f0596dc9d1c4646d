"""Firmware quirks behind one interface, chosen from HEARTBEAT.autopilot.

PX4 packs its mode as ``custom_mode = main_mode << 16 | sub_mode << 24`` (OFFBOARD: main 6);
ArduPilot Copter numbers modes (GUIDED 4, LOITER 5, LAND 9, BRAKE 17). Takeoff altitude differs
too: PX4's MAV_CMD_NAV_TAKEOFF param7 is AMSL, ArduPilot's is relative to home.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from .messages import (
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    NAN,
)

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
AutopilotName = Literal["px4", "ardupilot", "unknown"]


@dataclass(frozen=True)
class CommandSpec:
    """One COMMAND_LONG to send: ``command`` id, 7 ``params``, a ``name`` for outcomes."""

    name: str
    command: int
    params: tuple[float, ...]


class Autopilot:
    """Base: a firmware we do not know the modes of (commands that need modes are refused)."""

    name: ClassVar[AutopilotName] = "unknown"

    def mode_name(self, custom_mode: int, base_mode: int) -> str:
        custom = base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return f"CUSTOM({custom_mode})" if custom else "UNKNOWN"

    def _set_mode(self, name: str, p2: float, p3: float = 0.0) -> CommandSpec:
        return CommandSpec(f"set_mode {name}", MAV_CMD_DO_SET_MODE,
                           (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), p2, p3))

    def offboard(self) -> CommandSpec:
        raise NotImplementedError(f"{self.name} autopilot: no known offboard/guided mode")

    def hold(self) -> CommandSpec:
        raise NotImplementedError(f"{self.name} autopilot: no known hold mode")

    def land(self) -> CommandSpec:
        # MAV_CMD_NAV_LAND at the current position: NaN yaw/lat/lon/alt mean "here, as is".
        return CommandSpec("land", MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, NAN, NAN, NAN, NAN))

    def takeoff_param7(self, altitude_m: float, home_alt_amsl: float | None) -> float:
        raise NotImplementedError(f"{self.name} autopilot: takeoff altitude convention unknown")

    def takeoff(self, altitude_m: float, home_alt_amsl: float | None) -> CommandSpec:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (param7 per firmware convention)."""
        return CommandSpec("takeoff", MAV_CMD_NAV_TAKEOFF,
                           (0.0, 0.0, 0.0, NAN, NAN, NAN,
                            self.takeoff_param7(altitude_m, home_alt_amsl)))

    def is_offboard(self, mode: str) -> bool:
        return False

    @staticmethod
    def from_heartbeat(autopilot: int) -> Autopilot:
        if autopilot == MAV_AUTOPILOT_PX4:
            return PX4()
        if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return ArduCopter()
        return Autopilot()


PX4_MAIN_MODES: dict[int, str] = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO",
                                  6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE", 9: "SIMPLE",
                                  10: "TERMINATION"}
PX4_AUTO_SUB_MODES: dict[int, str] = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION",
                                      5: "RTL", 6: "LAND", 7: "RTGS", 8: "FOLLOW_TARGET",
                                      9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_POSCTL_SUB_MODES: dict[int, str] = {1: "ORBIT", 2: "SLOW"}
PX4_OFFBOARD = 6
PX4_AUTO = 4
PX4_AUTO_LOITER = 3


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


class PX4(Autopilot):
    name: ClassVar[AutopilotName] = "px4"

    def mode_name(self, custom_mode: int, base_mode: int) -> str:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        text = PX4_MAIN_MODES.get(main)
        if text is None:
            return f"PX4({main},{sub})"
        if main == PX4_AUTO:
            return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
        if main == 3 and sub in PX4_POSCTL_SUB_MODES:
            return f"POSCTL.{PX4_POSCTL_SUB_MODES[sub]}"
        return text

    def offboard(self) -> CommandSpec:
        return self._set_mode("OFFBOARD", float(PX4_OFFBOARD))

    def hold(self) -> CommandSpec:
        return self._set_mode("AUTO.LOITER", float(PX4_AUTO), float(PX4_AUTO_LOITER))

    def takeoff_param7(self, altitude_m: float, home_alt_amsl: float | None) -> float:
        # PX4 reads param7 as an AMSL altitude (NaN would use MIS_TAKEOFF_ALT instead).
        if home_alt_amsl is None:
            raise ValueError("PX4 takeoff needs the home altitude (AMSL); no HOME_POSITION or "
                             "GLOBAL_POSITION_INT seen yet")
        return home_alt_amsl + altitude_m

    def is_offboard(self, mode: str) -> bool:
        return mode == "OFFBOARD"


ARDUCOPTER_MODES: dict[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
    22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
    28: "TURTLE"}
ARDUCOPTER_MODE_NUMBERS: dict[str, int] = {v: k for k, v in ARDUCOPTER_MODES.items()}


class ArduCopter(Autopilot):
    name: ClassVar[AutopilotName] = "ardupilot"

    def mode_name(self, custom_mode: int, base_mode: int) -> str:
        return ARDUCOPTER_MODES.get(custom_mode, f"MODE({custom_mode})")

    def offboard(self) -> CommandSpec:
        return self._set_mode("GUIDED", 4.0)

    def hold(self) -> CommandSpec:
        return self._set_mode("LOITER", 5.0)

    def land(self) -> CommandSpec:
        # LAND mode lands where the copter is and disarms by itself (PROTOCOL.md, observed).
        return self._set_mode("LAND", 9.0)

    def takeoff_param7(self, altitude_m: float, home_alt_amsl: float | None) -> float:
        return altitude_m  # ArduCopter: metres above home

    def takeoff(self, altitude_m: float, home_alt_amsl: float | None) -> CommandSpec:
        # ArduCopter ignores params 1-6 for a copter takeoff; send zeros rather than NaN.
        return CommandSpec("takeoff", MAV_CMD_NAV_TAKEOFF,
                           (0.0,) * 6 + (self.takeoff_param7(altitude_m, home_alt_amsl),))

    def is_offboard(self, mode: str) -> bool:
        return mode == "GUIDED"
