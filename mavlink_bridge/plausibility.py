"""A plausibility gate on position fixes: a vehicle cannot teleport.

Between two fixes ``dt`` apart a vehicle moves at most ``v_max * dt + a_max * dt² / 2`` (plus
the fixes' own noise) and its velocity changes by at most ``a_max * dt``. A fix outside that
envelope around the last *trusted* fix is not believed: the vehicle is marked ``suspect`` and
the state handed on keeps the last trusted fix. It stays suspect until ``consistent_fixes``
fixes in a row agree with the trusted track again. If the trusted track has fallen silent and
the new fixes agree with each other for as long (a real jump: a GPS or EKF reset), the gate
re-anchors on them; while both tracks keep arriving (a spoofer beside the real vehicle) it stays
suspect.

Unsigned MAVLink cannot tell a forger from the vehicle; this gate only keeps a forged fix from
being flown to. Turn on signing for that (docs/service.md).

Pure: positions, velocities and times in; a verdict out. Times are wall seconds; ``time_scale``
converts them to vehicle seconds (stub fleets run faster than real time in tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class PlausibilityLimits:
    """What a vehicle can physically do; generous on purpose (this is a teleport detector)."""

    v_max: float = 20.0          # m/s, any axis combined
    a_max: float = 15.0          # m/s²
    position_noise_m: float = 3.0
    velocity_noise_ms: float = 2.0
    jitter_s: float = 0.2        # wall-clock arrival jitter allowed on top of dt
    consistent_fixes: int = 5
    reanchor_after_s: float = 1.0   # trusted track silent this long (vehicle s) before a jump is
                                    # believed
    time_scale: float = 1.0      # vehicle seconds per wall second

    def __post_init__(self) -> None:
        for name in ("v_max", "a_max", "position_noise_m", "velocity_noise_ms", "time_scale"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"plausibility {name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.reanchor_after_s) and self.reanchor_after_s >= 0):
            raise ValueError("plausibility reanchor_after_s must be >= 0, got "
                             f"{self.reanchor_after_s!r}")
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            raise ValueError(f"plausibility jitter_s must be >= 0, got {self.jitter_s!r}")
        if not (isinstance(self.consistent_fixes, int) and self.consistent_fixes >= 1):
            raise ValueError("plausibility consistent_fixes must be an int >= 1, got "
                             f"{self.consistent_fixes!r}")

    def envelope(self, dt_wall: float) -> tuple[float, float]:
        """(max distance m, max velocity change m/s) over ``dt_wall`` wall seconds."""
        dt = (max(0.0, dt_wall) + self.jitter_s) * self.time_scale
        return (self.v_max * dt + 0.5 * self.a_max * dt * dt + self.position_noise_m,
                self.a_max * dt + self.velocity_noise_ms)


@dataclass(frozen=True)
class Fix:
    position: Vec3
    velocity: Vec3
    t: float                     # wall seconds (the bridge clock)


@dataclass(frozen=True)
class Verdict:
    trusted: bool                # hand this fix on
    event: Literal["suspect", "trusted"] | None = None   # the state changed to this
    detail: str = ""


def _dist(a: Vec3, b: Vec3) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


class PlausibilityGate:
    """One vehicle's gate."""

    def __init__(self, limits: PlausibilityLimits | None = None) -> None:
        self.limits = limits or PlausibilityLimits()
        self.trusted: Fix | None = None
        self.suspect = False
        self.rejected = 0            # fixes not handed on
        self.suspect_events = 0
        self._ok_streak = 0          # trusted-consistent fixes in a row while suspect
        self._other: Fix | None = None   # the latest rejected fix (the rival track)
        self._other_streak = 0

    def _consistent(self, ref: Fix, fix: Fix) -> tuple[bool, str]:
        max_d, max_dv = self.limits.envelope(fix.t - ref.t)
        d = _dist(ref.position, fix.position)
        dv = _dist(ref.velocity, fix.velocity)
        if d > max_d:
            return False, f"position jumped {d:.1f} m in {fix.t - ref.t:.2f} s (at most " \
                          f"{max_d:.1f} m plausible)"
        if dv > max_dv:
            return False, f"velocity jumped {dv:.1f} m/s in {fix.t - ref.t:.2f} s (at most " \
                          f"{max_dv:.1f} m/s plausible)"
        return True, ""

    def check(self, position: Vec3, velocity: Vec3, t: float) -> Verdict:
        fix = Fix(position, velocity, t)
        ref = self.trusted
        if ref is None:
            self.trusted = fix
            return Verdict(True)
        ok, why = self._consistent(ref, fix)
        n = self.limits.consistent_fixes
        if ok:
            self.trusted = fix
            if not self.suspect:
                return Verdict(True)
            self._ok_streak += 1
            self._other_streak = 0
            if self._ok_streak >= n:
                self.suspect = False
                self._other = None
                return Verdict(True, "trusted", f"{n} consistent fixes in a row")
            return Verdict(True)
        self.rejected += 1
        self._ok_streak = 0
        other = self._other
        if other is not None and self._consistent(other, fix)[0]:
            self._other_streak += 1
        else:
            self._other_streak = 1
        self._other = fix
        # Re-anchor only when the trusted track has been silent for a while (any trusted fix
        # resets the rival streak): then the vehicle itself moved (GPS/EKF reset), not a second
        # sender beside it.
        silent_s = (fix.t - ref.t) * self.limits.time_scale
        if self._other_streak >= n and silent_s >= self.limits.reanchor_after_s:
            self.trusted = fix
            self.suspect = False
            self._other = None
            self._other_streak = 0
            return Verdict(True, "trusted", f"re-anchored on {n} consistent fixes after a jump "
                           f"({why})")
        if not self.suspect:
            self.suspect = True
            self.suspect_events += 1
            return Verdict(False, "suspect", why)
        return Verdict(False)
