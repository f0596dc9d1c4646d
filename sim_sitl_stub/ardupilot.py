"""ArduPilot Copter personality: numbered modes, GUIDED rules, silence until streams are asked for.

As observed on ArduCopter SITL (see PROTOCOL.md): only HEARTBEAT and STATUSTEXT are sent until the
GCS asks with MAV_CMD_SET_MESSAGE_INTERVAL; SET_POSITION_TARGET_LOCAL_NED is silently ignored
unless the copter is in GUIDED, armed and airborne; velocity/acceleration targets are dropped after
GUID_TIMEOUT and the copter hovers (position targets stay); MAV_CMD_NAV_TAKEOFF takes a *relative*
altitude in param7 and works only in GUIDED while armed on the ground; LAND lands and disarms.
Without RC, STABILIZE and LOITER hold position. ArduPilot's speed/accel parameters are in cm.
Before its EKF has an origin the copter sends no LOCAL_POSITION_NED and refuses to arm
(MAV_RESULT_FAILED + "PreArm: EKF not ready"); HOME_POSITION comes earlier (StubConfig
``home_after_s`` / ``origin_after_s``; real SITL: about 15 s and 37 s after boot).
"""

from __future__ import annotations

import math

from .config import StubConfig, ekf_times
from .control import FollowSetpoint, Setpoint
from .params import MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_REAL32, Param
from .personality import ACCEPTED, FAILED, SEV_CRITICAL, Autopilot

MODES: dict[str, int] = {
    "STABILIZE": 0,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "LAND": 9,
    "BRAKE": 17,
}
_BY_NUMBER = {v: k for k, v in MODES.items()}
ARMABLE = frozenset({"STABILIZE", "GUIDED", "LOITER"})
FORCE_SET = 512  # SET_POSITION_TARGET_LOCAL_NED type_mask bits
ACCEL_IGNORE = 64 | 128 | 256


class ArduCopter(Autopilot):
    name = "ardupilot"
    mav_autopilot = 3  # MAV_AUTOPILOT_ARDUPILOTMEGA
    param_encoding = "c_cast"
    mission_home_at_seq0 = True  # its home is mission item 0 (sim_sitl_stub.mission)

    def initial_mode(self) -> str:
        return "STABILIZE"

    def make_params(self, sysid: int, config: StubConfig) -> list[Param]:
        f, i8 = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT8
        return [
            Param("SYSID_THISMAV", float(sysid), i8, 1, 255),
            Param("GUID_TIMEOUT", 3.0, f, 0.1, 5.0),
            Param("DISARM_DELAY", 10.0, i8, 0, 127),
            Param("WPNAV_ACCEL", config.a_max * 100.0, f, 50.0, 5000.0),
            Param("WPNAV_SPEED", 500.0, f, 10.0, 2000.0),
            Param("WPNAV_SPEED_UP", 250.0, f, 10.0, 1000.0),
            Param("LAND_SPEED", 50.0, f, 30.0, 200.0),
            Param("RTL_ALT", 1500.0, f, 200.0, 300000.0),
        ]

    @property
    def custom_mode(self) -> int:
        return MODES[self.mode]

    def default_stream_rates(self) -> dict[int, float]:
        return {}

    def horizontal_accel_limit(self) -> float:
        return self.params.get("WPNAV_ACCEL") / 100.0

    def rtl_speed(self) -> float:
        return self.params.get("WPNAV_SPEED") / 100.0

    def land_speed(self) -> float:
        return self.params.get("LAND_SPEED") / 100.0

    def preflight_disarm_s(self) -> float:
        return self.params.get("DISARM_DELAY")

    def landing_modes(self) -> frozenset[str]:
        return frozenset({"LAND", "RTL"})

    def arming_allowed_in_mode(self) -> str | None:
        return None if self.mode in ARMABLE else "Arm: Mode not armable"

    def not_ready_reply(self) -> tuple[int, str]:
        return FAILED, "PreArm: EKF not ready"

    def is_ready(self, t: float) -> bool:
        # No position estimate without an origin, whatever ready_after_s says.
        return super().is_ready(t) and self.has_origin(t)

    def has_home(self, t: float) -> bool:
        return t - self.start_time >= ekf_times(self.core.config)[0]

    def has_origin(self, t: float) -> bool:
        return t - self.start_time >= ekf_times(self.core.config)[1]

    def set_mode(self, base_mode: float, custom: float, sub: float, t: float) -> int:
        if not int(base_mode) & 1 or not math.isfinite(custom):
            return FAILED
        name = _BY_NUMBER.get(int(custom))
        if name is None:
            self.core.statustext(SEV_CRITICAL, f"Mode change to {int(custom)} failed: unsupported")
            return FAILED
        if name == "LAND":
            return self.land(t)
        if name == "RTL":
            return self.return_to_launch(t)
        if name == self.mode:
            return ACCEPTED
        self.mode = name
        if self.armed:
            self.hold()
        return ACCEPTED

    def takeoff(self, params: tuple[float, ...], t: float) -> int:
        alt = params[6]
        if self.mode != "GUIDED" or not self.armed or not self.pm.landed or not math.isfinite(alt):
            return FAILED
        self.start_takeoff(-max(alt, 0.5), self.params.get("WPNAV_SPEED_UP") / 100.0)
        return ACCEPTED

    def land(self, t: float) -> int:
        self.mode = "LAND"
        if self.armed:
            self.start_landing(self.land_speed())
        return ACCEPTED

    def return_to_launch(self, t: float) -> int:
        if not self.armed:
            return FAILED
        self.mode = "RTL"
        climb = self.params.get("WPNAV_SPEED_UP") / 100.0
        self.start_rtl(self.params.get("RTL_ALT") / 100.0, climb)
        return ACCEPTED

    def on_setpoint(self, setpoint: Setpoint, t: float) -> None:
        if self.mode != "GUIDED" or not self.armed or self.pm.on_ground:
            return
        if setpoint.type_mask & FORCE_SET and setpoint.type_mask & ACCEL_IGNORE != ACCEL_IGNORE:
            # FORCE_SET with an acceleration: ArduCopter drops the target and re-initialises
            # GUIDED (GCS_MAVLink_Copter.cpp: mode_guided.init()), so the copter stops following
            # and holds where it is (PROTOCOL.md: it leaves the guided target, observed).
            self.hold()
            return
        self.follow(setpoint)

    def update_timers(self, t: float) -> None:
        b = self.behaviour
        if not isinstance(b, FollowSetpoint) or b.setpoint.has_position:
            return
        if t - b.setpoint.time > self.params.get("GUID_TIMEOUT"):
            self.hold()
