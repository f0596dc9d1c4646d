"""StubConfig: the settings shared by every vehicle of a stub fleet (frozen, validated)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from .errors import StubConfigError
from .response import ResponseModel, preset

AutopilotName = Literal["px4", "ardupilot"]
AUTOPILOTS: tuple[str, ...] = ("px4", "ardupilot")


@dataclass(frozen=True)
class StubConfig:
    """Settings of a stub fleet; every time below is simulated time (see ``time_scale``).

    ``wind_ned`` is the wind velocity (m/s, NED, the direction the air moves); the vehicle feels
    it as a constant disturbance acceleration ``WIND_DRAG_PER_S * wind_ned`` while airborne
    (see ``dynamics.PointMass``). ``position_noise_m`` is the standard deviation of the Gaussian
    noise on reported positions (telemetry only; the true state in ``vehicle.state`` is exact).
    ``latency_s`` delays every datagram in both directions; ``packet_loss`` drops each datagram
    with that probability in both directions. ``seed`` makes noise and loss reproducible.
    ``signing_key`` (32 bytes) turns on MAVLink 2 message signing: every vehicle signs what it
    sends and ignores frames that are unsigned or signed with another key.
    ``home_after_s`` / ``origin_after_s`` (ArduPilot personality): when HOME_POSITION is first
    sent and when the EKF has an origin (LOCAL_POSITION_NED is sent, arming allowed). Real
    ArduCopter SITL: about 15 s and 37 s after boot, ready about 40 s. None: those proportions
    of ``ready_after_s`` (0.4 and 0.9), so a test that sets only ``ready_after_s`` sees the same
    order of events, shorter.

    How a vehicle answers acceleration setpoints (``response``, see ``sim_sitl_stub.response``):
    by default each personality flies its autopilot's measured response (PX4: open loop against
    drag, dead time, hold drift, noisy reported velocity; ArduPilot: jerk limit, dead time,
    overshoot, keeps its velocity). ``response`` set: every vehicle flies that model instead.
    ``ideal``: the first-order lag ``tau_s`` with gain 1 and nothing else (the stub before the
    measurements; overrides ``response``).
    """

    autopilot: AutopilotName = "px4"
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    spacing_m: float = 5.0
    ready_after_s: float = 2.0
    tau_s: float = 0.15
    a_max: float = 8.0
    v_max: float = 12.0
    physics_hz: float = 200.0
    time_scale: float = 1.0
    wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_noise_m: float = 0.0
    latency_s: float = 0.0
    packet_loss: float = 0.0
    seed: int = 0
    signing_key: bytes | None = None
    home_after_s: float | None = None
    origin_after_s: float | None = None
    ideal: bool = False
    response: ResponseModel | None = None

    def response_for(self, autopilot: str) -> ResponseModel | None:
        """The response model a vehicle of ``autopilot`` flies (None: the ideal lag)."""
        if self.ideal:
            return None
        return self.response if self.response is not None else preset(autopilot)

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise StubConfigError(
                f"StubConfig.autopilot={self.autopilot!r}: expected one of {AUTOPILOTS}"
            )
        if len(self.home) != 3 or not all(math.isfinite(v) for v in self.home):
            raise StubConfigError(f"StubConfig.home={self.home!r}: expected finite (lat, lon, alt)")
        lat, lon, _ = self.home
        if not (-89.0 <= lat <= 89.0 and -180.0 <= lon <= 180.0):
            raise StubConfigError(f"StubConfig.home={self.home!r}: latitude/longitude out of range")
        if len(self.wind_ned) != 3 or not all(math.isfinite(v) for v in self.wind_ned):
            raise StubConfigError(
                f"StubConfig.wind_ned={self.wind_ned!r}: expected 3 finite values"
            )
        _positive(self, "tau_s", "a_max", "v_max", "physics_hz", "time_scale")
        _non_negative(self, "spacing_m", "ready_after_s", "position_noise_m", "latency_s")
        for name in ("home_after_s", "origin_after_s"):
            if getattr(self, name) is not None:
                _non_negative(self, name)
        if self.physics_hz < 100.0:
            raise StubConfigError(f"StubConfig.physics_hz={self.physics_hz}: must be >= 100")
        if not 0.0 <= self.packet_loss < 1.0:
            raise StubConfigError(f"StubConfig.packet_loss={self.packet_loss}: must be in [0, 1)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise StubConfigError(f"StubConfig.seed={self.seed!r}: must be an int")
        if not isinstance(self.ideal, bool):
            raise StubConfigError(f"StubConfig.ideal={self.ideal!r}: must be a bool")
        if self.response is not None and not isinstance(self.response, ResponseModel):
            raise StubConfigError(
                f"StubConfig.response={self.response!r}: expected a ResponseModel or None"
            )
        if self.signing_key is not None and (
            not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32
        ):
            raise StubConfigError("StubConfig.signing_key: must be 32 bytes (MAVLink 2 signing)")


def _positive(config: StubConfig, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise StubConfigError(f"StubConfig.{name}={value!r}: must be a finite number > 0")


def _non_negative(config: StubConfig, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise StubConfigError(f"StubConfig.{name}={value!r}: must be a finite number >= 0")


def ekf_times(config: StubConfig) -> tuple[float, float]:
    """(home, origin) times after boot of the ArduPilot personality, simulated s."""
    home = config.home_after_s if config.home_after_s is not None else 0.4 * config.ready_after_s
    origin = (config.origin_after_s if config.origin_after_s is not None
              else 0.9 * config.ready_after_s)
    return home, origin
