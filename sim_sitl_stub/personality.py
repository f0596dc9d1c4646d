"""The autopilot base class: arming, landing detection and the behaviour that flies the vehicle.

A personality (``px4.PX4``, ``ardupilot.ArduCopter``) decides which commands and modes exist, what
they answer (MAV_RESULT) and which behaviour from ``control`` flies the vehicle; this base holds
what both share. It does no I/O: it talks back through the ``VehicleCore`` protocol (STATUSTEXT)
and reads the true state from the point mass. All times are simulated seconds.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Protocol

from .config import StubConfig
from .control import (
    Behaviour,
    Climb,
    Descend,
    FollowSetpoint,
    Hold,
    Idle,
    ReturnHome,
    Setpoint,
    clip_horizontal,
)
from .dynamics import GRAVITY, PointMass, Vec3
from .params import Encoding, Param, ParamTable

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6
FORCE_MAGIC = 21196.0
# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
LAND_DISARM_AFTER_S = 0.5
"""Landing detection: on the ground and at rest this long in a landing mode disarms."""


class VehicleCore(Protocol):
    """What a personality needs from its vehicle."""

    sysid: int
    config: StubConfig
    pm: PointMass

    def statustext(self, severity: int, text: str) -> None: ...


class Autopilot(ABC):
    """Flight logic shared by both personalities; subclasses define modes and commands."""

    name: ClassVar[str]
    mav_autopilot: ClassVar[int]
    param_encoding: ClassVar[Encoding]

    def __init__(self, core: VehicleCore, start_time: float) -> None:
        self.core = core
        self.pm = core.pm
        self.start_time = start_time
        self.armed = False
        self.mode = self.initial_mode()
        self.behaviour: Behaviour = Idle()
        self.params = ParamTable(self.make_params(core.sysid, core.config), self.param_encoding)
        self._landed_since: float | None = None

    # ---- personality-specific -------------------------------------------------------------
    @abstractmethod
    def initial_mode(self) -> str: ...

    @abstractmethod
    def make_params(self, sysid: int, config: StubConfig) -> list[Param]: ...

    @property
    @abstractmethod
    def custom_mode(self) -> int: ...

    @abstractmethod
    def default_stream_rates(self) -> dict[int, float]:
        """Message id -> Hz streamed without being asked (ArduPilot: none)."""

    @abstractmethod
    def set_mode(self, base_mode: float, custom: float, sub: float, t: float) -> int: ...

    @abstractmethod
    def takeoff(self, params: tuple[float, ...], t: float) -> int: ...

    @abstractmethod
    def land(self, t: float) -> int: ...

    @abstractmethod
    def return_to_launch(self, t: float) -> int: ...

    @abstractmethod
    def on_setpoint(self, setpoint: Setpoint, t: float) -> None: ...

    @abstractmethod
    def horizontal_accel_limit(self) -> float: ...

    @abstractmethod
    def arming_allowed_in_mode(self) -> str | None:
        """None if the current mode can arm, else the STATUSTEXT saying why not."""

    @abstractmethod
    def not_ready_reply(self) -> tuple[int, str]: ...

    @abstractmethod
    def preflight_disarm_s(self) -> float:
        """Auto-disarm after this long armed on the ground without a takeoff (<= 0: never)."""

    @abstractmethod
    def landing_modes(self) -> frozenset[str]: ...

    def on_takeoff_done(self, t: float) -> None:
        """The takeoff climb reached its altitude (PX4 switches to AUTO.LOITER): hold there."""
        b = self.behaviour
        if isinstance(b, Climb):
            self.behaviour = Hold((b.xy[0], b.xy[1], b.target_z))
        else:
            self.behaviour = Hold()

    def on_armed(self, t: float) -> None:  # noqa: B027 - optional hook
        """Hook after arming (PX4 resumes following setpoints when armed in OFFBOARD)."""

    def update_timers(self, t: float) -> None:  # noqa: B027 - optional hook
        """Per-step timers of the personality (offboard loss, guided timeout)."""

    # ---- shared ---------------------------------------------------------------------------
    def is_ready(self, t: float) -> bool:
        return t - self.start_time >= self.core.config.ready_after_s

    def has_home(self, t: float) -> bool:
        """HOME_POSITION is set (ArduPilot: some time after boot)."""
        return True

    def has_origin(self, t: float) -> bool:
        """The EKF has a local origin: LOCAL_POSITION_NED exists (ArduPilot: late)."""
        return True

    def arm(self, t: float, force: bool = False) -> int:
        if self.armed:
            return ACCEPTED
        if not force:
            if not self.is_ready(t):
                result, text = self.not_ready_reply()
                self.core.statustext(SEV_CRITICAL, text)
                return result
            why = self.arming_allowed_in_mode()
            if why is not None:
                self.core.statustext(SEV_CRITICAL, why)
                return FAILED
        self.armed = True
        self._landed_since = t
        self.behaviour = Idle() if self.pm.on_ground else Hold()
        self.core.statustext(SEV_INFO, "Armed")
        self.on_armed(t)
        return ACCEPTED

    def disarm(self, t: float, force: bool = False) -> int:
        if not self.armed:
            return ACCEPTED
        if not force and not self.pm.landed:
            self.core.statustext(SEV_CRITICAL, "Disarming denied: not landed")
            return DENIED if self.name == "px4" else FAILED
        self._disarm("Disarmed")
        return ACCEPTED

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.behaviour = Idle()
        self.core.statustext(SEV_INFO, text)

    def start_takeoff(self, target_z: float, speed: float) -> None:
        p = self.pm.p
        self.behaviour = Climb((p[0], p[1]), target_z, speed)

    def start_landing(self, speed: float) -> None:
        p = self.pm.p
        self.behaviour = Descend((p[0], p[1]), speed)

    def start_rtl(self, return_alt: float, climb_speed: float) -> None:
        self.behaviour = ReturnHome(
            self.pm.p, return_alt, climb_speed, self.rtl_speed(), self.land_speed()
        )

    def hold(self) -> None:
        self.behaviour = Hold() if not self.pm.on_ground else Idle()

    def follow(self, setpoint: Setpoint) -> None:
        if isinstance(self.behaviour, FollowSetpoint):
            self.behaviour.setpoint = setpoint
        else:
            self.behaviour = FollowSetpoint(setpoint)

    def _climbing(self) -> bool:
        b = self.behaviour
        return isinstance(b, Climb) or (isinstance(b, ReturnHome) and b.climbing)

    def _descending(self) -> bool:
        b = self.behaviour
        return isinstance(b, Descend) or (isinstance(b, ReturnHome) and b.descending)

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE for EXTENDED_SYS_STATE."""
        if self.pm.landed and not (self.armed and self._climbing()):
            return LANDED_ON_GROUND
        if isinstance(self.behaviour, Climb):
            return LANDED_TAKEOFF
        if self._descending():
            return LANDED_LANDING
        return LANDED_IN_AIR

    def command(self) -> Vec3:
        """Net acceleration command for this physics step (both parts of ``command_split``)."""
        own, ext = self.command_split()
        return own[0] + ext[0], own[1] + ext[1], own[2] + ext[2]

    def command_split(self) -> tuple[Vec3, Vec3]:
        """(the autopilot's own closed-loop command, the GCS's open-loop acceleration setpoint).

        An axis of a setpoint with only an acceleration is open loop: it goes through the
        vehicle's response model (``PointMass``). Every other command is the autopilot's own
        position/velocity control, which cancels its drag (integrators, hover thrust).
        """
        pm, b = self.pm, self.behaviour
        if not self.armed:
            return ((0.0, 0.0, 0.0) if pm.on_ground else (0.0, 0.0, GRAVITY)), (0.0, 0.0, 0.0)
        a = clip_horizontal(b.accel(pm.p, pm.v), self.horizontal_accel_limit())
        if pm.response is None:
            return a, (0.0, 0.0, 0.0)
        sp = b.setpoint if isinstance(b, FollowSetpoint) else None
        own, ext = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        for i in range(3):
            if sp is None or sp.position[i] is not None or sp.velocity[i] is not None:
                own[i] = a[i] + pm.drag(i) * pm.v[i]
            else:
                ext[i] = a[i]
        return (own[0], own[1], own[2]), (ext[0], ext[1], ext[2])

    def update(self, t: float) -> None:
        """Timers and behaviour transitions; called every physics step before ``command``."""
        self.update_timers(t)
        if not self.armed:
            return
        pm = self.pm
        if isinstance(self.behaviour, Climb) and self.behaviour.done:
            self.on_takeoff_done(t)
        if not pm.landed or self._climbing():
            self._landed_since = None
            return
        if self._landed_since is None:
            self._landed_since = t
        landed_for = t - self._landed_since
        if self.mode in self.landing_modes() or self._descending():
            if landed_for >= LAND_DISARM_AFTER_S:
                self._disarm("Landing detected, disarmed")
        else:
            delay = self.preflight_disarm_s()
            if delay > 0 and landed_for >= delay:
                self._disarm("Auto-disarmed: landed and idle")

    @abstractmethod
    def rtl_speed(self) -> float: ...

    @abstractmethod
    def land_speed(self) -> float: ...
