"""The autopilots' own flight behaviours (hold, climb, descend, go-to, follow setpoints).

Each behaviour maps the true state to a commanded net acceleration (local NED) for
``dynamics.PointMass``; they are what PX4's/ArduPilot's position controllers do when the GCS is
not commanding accelerations. Gains: a critically damped PD on position (natural frequency
1.5 rad/s, well below the 1 / tau_s bandwidth of the acceleration lag) and a P on velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .dynamics import Vec3

KP_POS = 2.25
KD_POS = 3.0
KV_VEL = 3.0
KP_ALT = 1.0
"""Climb/descent speed target per metre of altitude error (saturated at the climb speed)."""

BRAKE_DONE_SPEED = 0.3

# SET_POSITION_TARGET_LOCAL_NED type_mask "ignore" bits.
IGNORE_POS = (1, 2, 4)
IGNORE_VEL = (8, 16, 32)
IGNORE_ACC = (64, 128, 256)
FORCE_SET = 512


OptVec3 = tuple[float | None, float | None, float | None]


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED in the vehicle's local NED frame (None = ignored)."""

    time: float
    type_mask: int
    position: OptVec3
    velocity: OptVec3
    acceleration: OptVec3

    @classmethod
    def from_fields(cls, time: float, type_mask: int, pos: Vec3, vel: Vec3, acc: Vec3) -> Setpoint:
        def one(x: float, bit: int) -> float | None:
            return None if (type_mask & bit) or not math.isfinite(x) else float(x)

        def pick(values: Vec3, bits: tuple[int, int, int]) -> OptVec3:
            return one(values[0], bits[0]), one(values[1], bits[1]), one(values[2], bits[2])

        return cls(
            time, type_mask, pick(pos, IGNORE_POS), pick(vel, IGNORE_VEL), pick(acc, IGNORE_ACC)
        )

    @property
    def is_empty(self) -> bool:
        return all(x is None for x in (*self.position, *self.velocity, *self.acceleration))

    @property
    def has_position(self) -> bool:
        return any(x is not None for x in self.position)


class Behaviour:
    """Base: ``accel(p, v)`` is evaluated every physics step; ``done`` when its goal is met."""

    done: bool = False

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        raise NotImplementedError


class Idle(Behaviour):
    """Motors at idle on the ground (armed, not flying): zero net acceleration."""

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        return 0.0, 0.0, 0.0


class Hold(Behaviour):
    """Brake to rest (P on velocity), then hold that point with a PD (PX4 Hold, Copter BRAKE).

    Given a ``point``, hold it at once (after a takeoff: the target altitude)."""

    def __init__(self, point: Vec3 | None = None) -> None:
        self.point = point

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        if self.point is None:
            if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > BRAKE_DONE_SPEED**2:
                return -KV_VEL * v[0], -KV_VEL * v[1], -KV_VEL * v[2]
            self.point = (p[0], p[1], p[2])
        hx, hy, hz = self.point
        return (
            KP_POS * (hx - p[0]) - KD_POS * v[0],
            KP_POS * (hy - p[1]) - KD_POS * v[1],
            KP_POS * (hz - p[2]) - KD_POS * v[2],
        )


class Climb(Behaviour):
    """Vertical speed-limited move to ``target_z`` (takeoff), holding the horizontal position."""

    def __init__(self, xy: tuple[float, float], target_z: float, speed: float) -> None:
        self.xy, self.target_z, self.speed = xy, target_z, speed

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        err = self.target_z - p[2]
        vz_sp = max(-self.speed, min(self.speed, KP_ALT * err))
        if abs(err) < 0.1 and abs(v[2]) < 0.2:
            self.done = True
        return (
            KP_POS * (self.xy[0] - p[0]) - KD_POS * v[0],
            KP_POS * (self.xy[1] - p[1]) - KD_POS * v[1],
            KV_VEL * (vz_sp - v[2]),
        )


class Descend(Behaviour):
    """Descend at ``speed`` (m/s, down) over a fixed horizontal point until on the ground (land)."""

    def __init__(self, xy: tuple[float, float], speed: float) -> None:
        self.xy, self.speed = xy, speed

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        return (
            KP_POS * (self.xy[0] - p[0]) - KD_POS * v[0],
            KP_POS * (self.xy[1] - p[1]) - KD_POS * v[1],
            KV_VEL * (self.speed - v[2]),
        )


class GoTo(Behaviour):
    """Fly horizontally at up to ``speed`` to ``xy`` holding altitude ``z`` (RTL cruise)."""

    def __init__(self, xy: tuple[float, float], z: float, speed: float) -> None:
        self.xy, self.z, self.speed = xy, z, speed

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        ex, ey = self.xy[0] - p[0], self.xy[1] - p[1]
        dist = math.hypot(ex, ey)
        if dist < 0.3 and math.hypot(v[0], v[1]) < 0.3:
            self.done = True
        # Speed target sqrt-shaped near the goal so the approach decelerates within the PD's reach.
        v_mag = min(self.speed, KP_POS / KD_POS * dist) if dist > 1e-9 else 0.0
        vx_sp, vy_sp = (v_mag * ex / dist, v_mag * ey / dist) if dist > 1e-9 else (0.0, 0.0)
        return (
            KV_VEL * (vx_sp - v[0]),
            KV_VEL * (vy_sp - v[1]),
            KP_POS * (self.z - p[2]) - KD_POS * v[2],
        )


class ReturnHome(Behaviour):
    """RTL: climb to the return altitude (if lower), fly to home (local origin), descend."""

    def __init__(
        self,
        p: list[float],
        return_alt: float,
        climb_speed: float,
        cruise_speed: float,
        land_speed: float,
    ) -> None:
        self.cruise_speed, self.land_speed = cruise_speed, land_speed
        self.phase: Behaviour = Climb((p[0], p[1]), min(p[2], -return_alt), climb_speed)

    @property
    def climbing(self) -> bool:
        return isinstance(self.phase, Climb)

    @property
    def descending(self) -> bool:
        return isinstance(self.phase, Descend)

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        phase = self.phase
        if phase.done and isinstance(phase, Climb):
            self.phase = GoTo((0.0, 0.0), phase.target_z, self.cruise_speed)
        elif phase.done and isinstance(phase, GoTo):
            self.phase = Descend((0.0, 0.0), self.land_speed)
        return self.phase.accel(p, v)


class FollowSetpoint(Behaviour):
    """Track the latest GCS setpoint: ``a = a_sp + KP (p_sp - p) + KV (v_sp - v)`` per axis.

    An axis with a position but no velocity target is damped toward rest; an axis with nothing
    set keeps its velocity (zero net acceleration), which is how an acceleration-only setpoint
    with afz = 0 holds the climb rate (zero: the altitude).
    """

    def __init__(self, setpoint: Setpoint) -> None:
        self.setpoint = setpoint

    def accel(self, p: list[float], v: list[float]) -> Vec3:
        sp = self.setpoint
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            a = 0.0
            ps, vs, acc = sp.position[i], sp.velocity[i], sp.acceleration[i]
            if ps is not None:
                a += KP_POS * (ps - p[i])
                if vs is None:
                    a -= KD_POS * v[i]
            if vs is not None:
                a += KV_VEL * (vs - v[i])
            if acc is not None:
                a += acc
            out[i] = a
        return out[0], out[1], out[2]


def clip_horizontal(a: Vec3, limit: float) -> Vec3:
    """Scale the horizontal part of ``a`` down to ``limit`` (MPC_ACC_HOR_MAX / WPNAV_ACCEL)."""
    ax, ay, az = a
    norm = math.hypot(ax, ay)
    if norm > limit > 0.0:
        k = limit / norm
        return ax * k, ay * k, az
    return a
