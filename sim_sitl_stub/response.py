"""How an autopilot turns an acceleration setpoint into acceleration: the honest response models.

Measured on real firmware in SITL (docs/vehicle-model.md, /work/shared/PROTOCOL.md "Measured
response"), per axis::

    a_cmd --jerk limit J--> --dead time L--> x K --lag--> y ;   dv/dt = y - D v + b

* PX4 v1.14 (SIH): no jerk limit, dead time 0.1 s horizontal / 0.02 s vertical, first-order lag
  tau 0.07 / 0.04 s, K 1 and *linear drag* D 1.0 /s (SIH's default): an acceleration setpoint is
  flown open loop against drag, so +1 m/s² for 2 s then -1 for 2 s peaks at ~0.87 m/s instead
  of 2. At zero command it drifts (a slowly turning bias acceleration ``b``), and the velocity
  it *reports* carries a correlated estimator error (``velocity_noise``) while the true state is
  what moves.
* ArduCopter 4.7: the command passes a ~5.6 m/s³ jerk limit, then 0.07 s dead time, K 1.02 and a
  lightly damped second-order tracking (the position controller chasing its shaped target: 13-15 %
  acceleration overshoot); no drag, so at zero command it keeps the velocity it has, and the
  +1/-1 profile leaves ~K / J = +0.18 m/s.
* ``IDEAL``: today's stub, a first-order lag tau 0.15 s, K 1 (``PointMass`` integrates it exactly).

Everything here is plain floats (the stub steps many vehicles at 200 Hz): a ring buffer for the
dead time, an exact zero-order-hold update for the lag (first or second order, precomputed per
step length), an exact update of the drag given the step's mean acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from .errors import StubConfigError

AXIS_KEYS: dict[str, str] = {
    "gain": "gain",
    "tau": "tau_s",
    "dead_time": "dead_time_s",
    "drag": "drag_per_s",
    "jerk": "jerk_max",
    "damping": "damping",
}
MODEL_KEYS: dict[str, str] = {
    "drift": "drift_accel",
    "drift_period": "drift_period_s",
    "noise": "velocity_noise",
    "noise_tau": "velocity_noise_tau_s",
}


@dataclass(frozen=True)
class AxisResponse:
    """Response of one axis group (horizontal or vertical) to its acceleration setpoint.

    ``jerk_max`` = inf: no jerk limit. ``damping`` None: first-order lag with time constant
    ``tau_s``; a number: second-order lag with natural frequency 1 / ``tau_s`` and that damping
    ratio (what makes ArduCopter overshoot).
    """

    gain: float = 1.0
    tau_s: float = 0.05
    dead_time_s: float = 0.0
    drag_per_s: float = 0.0
    jerk_max: float = math.inf
    damping: float | None = None

    def __post_init__(self) -> None:
        for key, name in AXIS_KEYS.items():
            value = getattr(self, name)
            if name == "damping" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
                raise StubConfigError(f"response {key}={value!r}: must be a number")
        if not 0.1 <= self.gain <= 10.0:
            raise StubConfigError(f"response gain={self.gain}: must be in [0.1, 10]")
        if not 0.001 <= self.tau_s <= 2.0:
            raise StubConfigError(f"response tau={self.tau_s}: must be in [0.001, 2] s")
        if not 0.0 <= self.dead_time_s <= 2.0:
            raise StubConfigError(f"response dead_time={self.dead_time_s}: must be in [0, 2] s")
        if not 0.0 <= self.drag_per_s <= 20.0:
            raise StubConfigError(f"response drag={self.drag_per_s}: must be in [0, 20] /s")
        if not self.jerk_max > 0.0:
            raise StubConfigError(f"response jerk={self.jerk_max}: must be > 0 m/s^3 (inf: none)")
        if self.damping is not None and not 0.05 <= self.damping <= 5.0:
            raise StubConfigError(f"response damping={self.damping}: must be in [0.05, 5]")


@dataclass(frozen=True)
class ResponseModel:
    """A vehicle's response: horizontal and vertical axes, hold drift and velocity-report noise.

    ``drift_accel`` (m/s²) is the magnitude of a horizontal bias acceleration whose direction turns
    once per ``drift_period_s`` (PX4 drifts ``drift_accel / drag`` m/s at zero command).
    ``velocity_noise`` is the RMS (m/s, per axis) of the error on the *reported* velocity, a
    first-order Gauss-Markov process with correlation time ``velocity_noise_tau_s``.
    """

    name: str = "custom"
    horizontal: AxisResponse = AxisResponse()
    vertical: AxisResponse = AxisResponse()
    drift_accel: float = 0.0
    drift_period_s: float = 120.0
    velocity_noise: float = 0.0
    velocity_noise_tau_s: float = 1.0

    def __post_init__(self) -> None:
        for key, name in MODEL_KEYS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise StubConfigError(f"response {key}={value!r}: must be a number")
        if not (math.isfinite(self.drift_accel) and 0.0 <= self.drift_accel <= 5.0):
            raise StubConfigError(f"response drift={self.drift_accel}: must be in [0, 5] m/s^2")
        if not (math.isfinite(self.velocity_noise) and 0.0 <= self.velocity_noise <= 5.0):
            raise StubConfigError(f"response noise={self.velocity_noise}: must be in [0, 5] m/s")
        periods = (("drift_period", "drift_period_s"), ("noise_tau", "velocity_noise_tau_s"))
        for key, name in periods:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise StubConfigError(f"response {key}={value}: must be a finite number > 0 s")

    def axis(self, i: int) -> AxisResponse:
        return self.vertical if i == 2 else self.horizontal


PX4_RESPONSE = ResponseModel(
    name="px4",
    horizontal=AxisResponse(gain=1.0, tau_s=0.07, dead_time_s=0.1, drag_per_s=1.0),
    vertical=AxisResponse(gain=1.0, tau_s=0.04, dead_time_s=0.02, drag_per_s=1.0),
    drift_accel=0.15,
    drift_period_s=90.0,
    velocity_noise=0.2,
    velocity_noise_tau_s=0.8,
)
ARDUPILOT_RESPONSE = ResponseModel(
    name="ardupilot",
    horizontal=AxisResponse(gain=1.02, tau_s=0.05, dead_time_s=0.07, jerk_max=5.6, damping=0.45),
    vertical=AxisResponse(gain=1.02, tau_s=0.05, dead_time_s=0.07, jerk_max=5.6, damping=0.45),
)
IDEAL_RESPONSE = ResponseModel(
    name="ideal",
    horizontal=AxisResponse(gain=1.0, tau_s=0.15),
    vertical=AxisResponse(gain=1.0, tau_s=0.15),
)
PRESETS: dict[str, ResponseModel] = {
    "px4": PX4_RESPONSE,
    "ardupilot": ARDUPILOT_RESPONSE,
    "ideal": IDEAL_RESPONSE,
}


def preset(name: str) -> ResponseModel:
    """The measured default of an autopilot (``px4``, ``ardupilot``) or ``ideal``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise StubConfigError(
            f"response preset {name!r}: expected one of {tuple(PRESETS)}"
        ) from None


def parse_response(text: str) -> ResponseModel:
    """Parse ``"px4"`` or ``"[preset=NAME,]key=value,..."`` into a :class:`ResponseModel`.

    Axis keys (``gain tau dead_time drag jerk damping``) set both axis groups; prefixed ``h.`` or
    ``v.`` they set one. Model keys: ``drift drift_period noise noise_tau``. Without ``preset``
    the base is a plain vehicle (K 1, tau 0.05 s, no delay, drag, jerk limit, drift or noise).
    """
    text = text.strip()
    if not text:
        raise StubConfigError("response: empty specification")
    if "=" not in text:
        return preset(text)
    items: list[tuple[str, str]] = []
    for part in text.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise StubConfigError(f"response: {part!r} is not key=value")
        items.append((key.strip(), value.strip()))
    base = ResponseModel()
    for key, value in items:
        if key == "preset":
            base = replace(preset(value), name="custom")
    horizontal: dict[str, object] = {}
    vertical: dict[str, object] = {}
    model: dict[str, object] = {}
    for key, value in items:
        if key == "preset":
            continue
        group, dot, name = key.rpartition(".")
        if dot and group not in ("h", "v"):
            raise StubConfigError(f"response {key!r}: axis prefix must be h. or v.")
        if name in AXIS_KEYS:
            number = _number(key, value)
            field = AXIS_KEYS[name]
            if group in ("", "h"):
                horizontal[field] = number
            if group in ("", "v"):
                vertical[field] = number
        elif name in MODEL_KEYS and not dot:
            model[MODEL_KEYS[name]] = _number(key, value)
        else:
            known = sorted([*AXIS_KEYS, *MODEL_KEYS, "preset"])
            raise StubConfigError(f"response: unknown key {key!r} (known: {', '.join(known)})")
    return replace(
        base,
        horizontal=replace(base.horizontal, **horizontal),  # type: ignore[arg-type]
        vertical=replace(base.vertical, **vertical),  # type: ignore[arg-type]
        **model,  # type: ignore[arg-type]
    )


def _number(key: str, value: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise StubConfigError(f"response {key}={value!r}: not a number") from None


def describe(model: ResponseModel) -> dict[str, object]:
    """Plain-dict view (for logs, docs and the service's plant summary)."""
    out: dict[str, object] = {"name": model.name}
    for label, axis in (("horizontal", model.horizontal), ("vertical", model.vertical)):
        out[label] = {f.name: getattr(axis, f.name) for f in fields(axis)}
    for name in MODEL_KEYS.values():
        out[name] = getattr(model, name)
    return out


def _expm2(m: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """exp of a 2x2 matrix (row major) by scaling and squaring of a Taylor series."""
    a, b, c, d = m
    norm = max(abs(a) + abs(b), abs(c) + abs(d))
    k = max(0, math.ceil(math.log2(norm)) + 4) if norm > 0 else 0
    s = 2.0**-k
    a, b, c, d = a * s, b * s, c * s, d * s
    ra, rb, rc, rd = 1.0, 0.0, 0.0, 1.0  # result
    ta, tb, tc, td = 1.0, 0.0, 0.0, 1.0  # term
    for n in range(1, 18):
        ta, tb, tc, td = (
            (ta * a + tb * c) / n,
            (ta * b + tb * d) / n,
            (tc * a + td * c) / n,
            (tc * b + td * d) / n,
        )
        ra, rb, rc, rd = ra + ta, rb + tb, rc + tc, rd + td
    for _ in range(k):
        ra, rb, rc, rd = ra * ra + rb * rc, ra * rb + rb * rd, rc * ra + rd * rc, rc * rb + rd * rd
    return ra, rb, rc, rd


class AxisFilter:
    """State of one axis: jerk-limited command, dead-time ring buffer, lag; ``step`` per dt.

    ``step(u)`` returns the lag output averaged over the step (what the velocity integrates);
    ``y`` is its value at the end of the step.
    """

    __slots__ = (
        "_buf",
        "_e",
        "_first",
        "_g0",
        "_g1",
        "_i",
        "_jstep",
        "_p00",
        "_p01",
        "_p10",
        "_p11",
        "gain",
        "s",
        "y",
        "yd",
    )

    def __init__(self, axis: AxisResponse, dt: float) -> None:
        self.gain = axis.gain
        self._jstep = axis.jerk_max * dt
        n = round(axis.dead_time_s / dt)
        self._buf = [0.0] * n
        self._i = 0
        self.s = self.y = self.yd = 0.0
        self._first = axis.damping is None
        self._e = math.exp(-dt / axis.tau_s)
        self._p00 = self._p01 = self._p10 = self._p11 = self._g0 = self._g1 = 0.0
        if not self._first:
            # y'' = w^2 (u - y) - 2 zeta w y', zero-order hold of u over dt: x+ = P x + G u.
            w = 1.0 / axis.tau_s
            z = axis.damping
            p = _expm2((0.0, dt, -w * w * dt, -2.0 * z * w * dt))
            self._p00, self._p01, self._p10, self._p11 = p
            # G = A^-1 (P - I) B with B = (0, w^2): A^-1 = [[-2 z/w, -1/w^2], [1, 0]].
            self._g0 = (-2.0 * z / w) * p[1] * w * w - (p[3] - 1.0)
            self._g1 = p[1] * w * w

    def reset(self) -> None:
        self.s = self.y = self.yd = 0.0
        for k in range(len(self._buf)):
            self._buf[k] = 0.0

    def step(self, u: float) -> float:
        j = self._jstep
        d = u - self.s
        if d > j:
            d = j
        elif d < -j:
            d = -j
        self.s += d
        x = self.s
        buf = self._buf
        if buf:
            i = self._i
            x, buf[i] = buf[i], x
            self._i = i + 1 if i + 1 < len(buf) else 0
        x *= self.gain
        y0 = self.y
        if self._first:
            self.y = x + (y0 - x) * self._e
        else:
            yd = self.yd
            self.y = self._p00 * y0 + self._p01 * yd + self._g0 * x
            self.yd = self._p10 * y0 + self._p11 * yd + self._g1 * x
        return 0.5 * (y0 + self.y)


class Drift:
    """Horizontal bias acceleration of constant magnitude whose direction turns slowly."""

    __slots__ = ("_c", "_rc", "_rs", "_s", "magnitude")

    def __init__(self, magnitude: float, period_s: float, phase: float, dt: float) -> None:
        self.magnitude = magnitude
        self._c, self._s = math.cos(phase), math.sin(phase)
        w = 2.0 * math.pi / period_s * dt
        self._rc, self._rs = math.cos(w), math.sin(w)

    def step(self) -> tuple[float, float]:
        c, s = self._c, self._s
        self._c, self._s = c * self._rc - s * self._rs, s * self._rc + c * self._rs
        m = self.magnitude
        return m * self._c, m * self._s


def drag_step(v: float, f: float, drag: float, e: float, h: float) -> float:
    """Exact ``v(h)`` of ``dv/dt = f - drag v`` (``e = exp(-drag h)``)."""
    if drag == 0.0:
        return v + f * h
    return v * e + f / drag * (1.0 - e)
