"""PX4 personality: custom_mode = main << 16 | sub << 24, OFFBOARD rules, PX4 parameters.

Behaviour follows PX4 v1.14+ commander/navigator as seen from MAVLink: OFFBOARD (main mode 6)
engages once the last SET_POSITION_TARGET_LOCAL_NED is younger than COM_OF_LOSS_T (offboardCheck.cpp
``data_is_recent``: one fresh setpoint is enough, which is what MAVSDK's "one set_*() then
start()" relies on); losing the stream for COM_OF_LOSS_T falls back to Hold (AUTO.LOITER, the
COM_OBL_RC_ACT default without RC); MAV_CMD_NAV_TAKEOFF takes an AMSL altitude in param7 (NaN:
MIS_TAKEOFF_ALT above home; below MIS_TAKEOFF_ALT is raised to it, with a STATUSTEXT), climbs at
MPC_TKO_SPEED in AUTO.TAKEOFF, then holds in AUTO.LOITER.
There is no RC in the stub, so MANUAL/ALTCTL/POSCTL hold position like AUTO.LOITER.
"""

from __future__ import annotations

import math
from collections import deque

from .config import StubConfig
from .control import FollowSetpoint, Setpoint
from .params import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, Param
from .personality import (
    ACCEPTED,
    DENIED,
    SEV_CRITICAL,
    SEV_WARNING,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    Autopilot,
    VehicleCore,
)

MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_OFFBOARD = 1, 2, 3, 4, 6
SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 2, 3, 4, 5, 6

MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0),
    "ALTCTL": (MAIN_ALTCTL, 0),
    "POSCTL": (MAIN_POSCTL, 0),
    "AUTO.TAKEOFF": (MAIN_AUTO, SUB_TAKEOFF),
    "AUTO.LOITER": (MAIN_AUTO, SUB_LOITER),
    "AUTO.MISSION": (MAIN_AUTO, SUB_MISSION),
    "AUTO.RTL": (MAIN_AUTO, SUB_RTL),
    "AUTO.LAND": (MAIN_AUTO, SUB_LAND),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
}
_BY_NUMBERS = {v: k for k, v in MODES.items()}

RATE_WINDOW_S = 1.0

# MAVLink message ids and the rates PX4 streams them at on its API link without being asked
# (kept below PX4's "onboard" profile to spare CPU in 64-vehicle fleets).
DEFAULT_RATES_HZ: dict[int, float] = {
    1: 2.0,  # SYS_STATUS
    24: 5.0,  # GPS_RAW_INT
    30: 20.0,  # ATTITUDE
    32: 20.0,  # LOCAL_POSITION_NED
    33: 20.0,  # GLOBAL_POSITION_INT
    147: 1.0,  # BATTERY_STATUS
    242: 0.5,  # HOME_POSITION
    245: 5.0,  # EXTENDED_SYS_STATE
}


def custom_mode_of(name: str) -> int:
    main, sub = MODES[name]
    return main << 16 | sub << 24


def mode_name_of(custom_mode: int) -> str | None:
    """PX4 mode name of a HEARTBEAT custom_mode, None if not a mode the stub knows."""
    return _BY_NUMBERS.get(((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF))


class PX4(Autopilot):
    name = "px4"
    mav_autopilot = 12  # MAV_AUTOPILOT_PX4
    param_encoding = "bytewise"

    def __init__(self, core: VehicleCore, start_time: float) -> None:
        super().__init__(core, start_time)
        self._setpoint_times: deque[float] = deque(maxlen=256)
        self._last_setpoint: Setpoint | None = None

    def initial_mode(self) -> str:
        return "AUTO.LOITER"

    def make_params(self, sysid: int, config: StubConfig) -> list[Param]:
        f, i = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32
        return [
            Param("MAV_SYS_ID", float(sysid), i, 1, 254),
            Param("COM_OF_LOSS_T", 1.0, f, 0.0, 60.0),
            Param("COM_DISARM_PRFLT", 10.0, f, -1.0, 20.0),
            Param("MIS_TAKEOFF_ALT", 2.5, f, 0.0, 1000.0),
            Param("MPC_TKO_SPEED", 1.5, f, 0.1, 5.0),
            Param("MPC_LAND_SPEED", 0.7, f, 0.1, 5.0),
            Param("MPC_ACC_HOR_MAX", config.a_max, f, 0.1, 50.0),
            Param("MPC_XY_CRUISE", 5.0, f, 0.1, 20.0),
            Param("RTL_RETURN_ALT", 60.0, f, 0.0, 1000.0),
        ]

    @property
    def custom_mode(self) -> int:
        return custom_mode_of(self.mode)

    def default_stream_rates(self) -> dict[int, float]:
        return dict(DEFAULT_RATES_HZ)

    def horizontal_accel_limit(self) -> float:
        return self.params.get("MPC_ACC_HOR_MAX")

    def rtl_speed(self) -> float:
        return self.params.get("MPC_XY_CRUISE")

    def land_speed(self) -> float:
        return self.params.get("MPC_LAND_SPEED")

    def preflight_disarm_s(self) -> float:
        return self.params.get("COM_DISARM_PRFLT")

    def landing_modes(self) -> frozenset[str]:
        return frozenset({"AUTO.LAND", "AUTO.RTL"})

    def arming_allowed_in_mode(self) -> str | None:
        if self.mode in ("AUTO.LAND", "AUTO.RTL", "AUTO.MISSION"):
            return f"Arming denied: not allowed in {self.mode}"
        return None

    def not_ready_reply(self) -> tuple[int, str]:
        return TEMPORARILY_REJECTED, "Arming denied: estimator not ready"

    def setpoint_rate_hz(self, t: float) -> float:
        """Setpoints received over the last RATE_WINDOW_S, per second."""
        cutoff = t - RATE_WINDOW_S
        return sum(1 for s in self._setpoint_times if s > cutoff) / RATE_WINDOW_S

    def setpoint_is_recent(self, t: float) -> bool:
        """PX4's offboard availability: the last setpoint is younger than COM_OF_LOSS_T."""
        if self._last_setpoint is None or not self._setpoint_times:
            return False
        return t - self._setpoint_times[-1] <= self.params.get("COM_OF_LOSS_T")

    def set_mode(self, base_mode: float, custom: float, sub: float, t: float) -> int:
        if not int(base_mode) & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            return UNSUPPORTED
        key = (int(custom), int(sub) if math.isfinite(sub) else 0)
        if key == (MAIN_AUTO, 0):
            key = (MAIN_AUTO, SUB_LOITER)
        name = _BY_NUMBERS.get(key)
        if name is None:
            self.core.statustext(SEV_CRITICAL, f"Mode {key[0]}.{key[1]} not supported")
            return UNSUPPORTED
        if name == self.mode:
            return ACCEPTED
        if name == "OFFBOARD":
            if not self.setpoint_is_recent(t):
                self.core.statustext(SEV_CRITICAL, "Switching to Offboard denied: no setpoints")
                return DENIED
            self.mode = name
            self.follow(self._last_setpoint)
            return ACCEPTED
        if name == "AUTO.MISSION":
            mission = getattr(self.core, "mission", None)
            if mission is not None and mission.items():
                # An uploaded mission is stored (sim_sitl_stub.mission) but not flown.
                self.core.statustext(SEV_CRITICAL, "Mission denied: stub does not fly missions")
            else:
                self.core.statustext(SEV_CRITICAL, "Mission denied: no valid mission")
            return DENIED
        if name == "AUTO.TAKEOFF":
            return self.takeoff((math.nan,) * 7, t)
        if name == "AUTO.LAND":
            return self.land(t)
        if name == "AUTO.RTL":
            return self.return_to_launch(t)
        self.mode = name
        self.hold()
        return ACCEPTED

    def takeoff(self, params: tuple[float, ...], t: float) -> int:
        if not self.armed:
            self.core.statustext(SEV_CRITICAL, "Takeoff denied: disarmed")
            return DENIED
        home_alt = self.core.config.home[2]
        alt_amsl = params[6]
        rel = (
            self.params.get("MIS_TAKEOFF_ALT")
            if not math.isfinite(alt_amsl)
            else (alt_amsl - home_alt)
        )
        minimum = self.params.get("MIS_TAKEOFF_ALT")
        if rel < minimum:
            # navigator/takeoff.cpp: a take-off below the minimum is raised to it, with a warning.
            self.core.statustext(
                SEV_WARNING, f"Using minimum takeoff altitude: {minimum:.2f} m"
            )
            rel = minimum
        self.mode = "AUTO.TAKEOFF"
        self.start_takeoff(-rel, self.params.get("MPC_TKO_SPEED"))
        return ACCEPTED

    def on_takeoff_done(self, t: float) -> None:
        self.mode = "AUTO.LOITER"
        super().on_takeoff_done(t)

    def land(self, t: float) -> int:
        self.mode = "AUTO.LAND"
        self.start_landing(self.land_speed())
        return ACCEPTED

    def return_to_launch(self, t: float) -> int:
        self.mode = "AUTO.RTL"
        self.start_rtl(self.params.get("RTL_RETURN_ALT"), self.params.get("MPC_TKO_SPEED") * 2)
        return ACCEPTED

    def on_armed(self, t: float) -> None:
        if self.mode == "OFFBOARD" and self._last_setpoint is not None:
            self.follow(self._last_setpoint)

    def on_setpoint(self, setpoint: Setpoint, t: float) -> None:
        self._setpoint_times.append(t)
        self._last_setpoint = setpoint
        if self.mode == "OFFBOARD":
            self.follow(setpoint)

    def update_timers(self, t: float) -> None:
        if self.mode != "OFFBOARD":
            return
        last = self._setpoint_times[-1] if self._setpoint_times else -math.inf
        if t - last > self.params.get("COM_OF_LOSS_T"):
            self.mode = "AUTO.LOITER"
            self.hold()
            self.core.statustext(SEV_WARNING, "Failsafe: offboard control lost, Hold activated")

    def follows_setpoints(self) -> bool:
        return self.mode == "OFFBOARD" and isinstance(self.behaviour, FollowSetpoint)
