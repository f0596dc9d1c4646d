"""service.control.model_check: the online check of a vehicle's response model, on fixes that
come late and with holes (a lossy, delayed link) as well as on clean ones."""

import math
import random
from collections import deque
from dataclasses import dataclass

import numpy as np

from service.control.identification import VehicleModels
from service.control.model_check import acting_integral, check_axis
from sim_sitl_stub.dynamics import DynamicsParams, PointMass
from sim_sitl_stub.response import parse_response

DT = 0.1
FIX_PERIOD = 0.05          # LOCAL_POSITION_NED at 20 Hz


@dataclass(frozen=True)
class Seen:
    position: tuple
    velocity: tuple
    autopilot: str = "px4"
    fix_age_s: float | None = None
    uplink_latency_s: float | None = None


def lossy_flight(spec: str, *, loss: float, latency_s: float, with_ages: bool,
                 seconds: float = 40.0, seed: int = 5) -> VehicleModels:
    """A PD controller flying a stub vehicle with the response ``spec`` through
    ``VehicleModels.command`` (as the loop does) over a link that drops ``loss`` of the fixes
    and delays fixes and setpoints by ``latency_s`` each way: hover, climb 3 m at 1 m/s, then
    north at 1.5 m/s, east and back. The tick sees the newest fix that has arrived (its age
    given to the check when ``with_ages``, as the bridge's ``fix_age_s``)."""
    rng = random.Random(seed)
    pm = PointMass(DynamicsParams(), position=(0.0, 0.0, -50.0), response=parse_response(spec))
    models = VehicleModels(DT, background=False)  # fits at fixed ticks: no thread timing
    in_flight: deque[tuple[float, tuple]] = deque()     # setpoints on their way up
    fixes: deque[tuple[float, tuple, tuple]] = deque()  # (sample time, p, v) on their way down
    seen = None
    acting = (0.0, 0.0, 0.0)
    ref = [0.0, 0.0, -50.0]
    t = 0.0
    next_fix = 0.0
    for _ in range(round(seconds / DT)):
        while fixes and fixes[0][0] + latency_s <= t:
            seen = fixes.popleft()
        if seen is not None:
            v_ref = [1.5 if 6.0 <= t < 20.0 else (-1.0 if t >= 28.0 else 0.0),
                     1.0 if 20.0 <= t < 28.0 else 0.0,
                     -1.0 if 2.0 <= t < 5.0 else 0.0]
            ref = [ref[i] + v_ref[i] * DT for i in range(3)]
            _, p, v = seen
            a = [1.0 * (ref[i] - p[i]) + 1.5 * (v_ref[i] - v[i]) for i in range(3)]
            norm = math.sqrt(sum(x * x for x in a))
            a = [x * min(1.0, 3.0 / norm) for x in a] if norm > 0 else a
            cmd = models.command(1, a, v, "px4", 3.0)
            state = Seen(p, v, fix_age_s=(t - seen[0]) if with_ages else None,
                         uplink_latency_s=latency_s if with_ages else None)
            models.observe(t, {1: state}, {1: cmd})
            in_flight.append((t + latency_s, cmd))
        for _ in range(20):
            now = t + _ * DT / 20
            while in_flight and in_flight[0][0] <= now:
                acting = in_flight.popleft()[1]
            if now >= next_fix:
                next_fix += FIX_PERIOD
                if rng.random() >= loss:
                    fixes.append((now, tuple(pm.p), tuple(pm.v)))
            pm.step((0.0, 0.0, 0.0), acting)
        t += DT
    return models


def test_a_correct_model_on_a_lossy_delayed_link_is_not_rejected():
    """20 % of the fixes lost, 0.2 s each way: the PX4 default model of a vehicle that flies
    it stays in use (a check on tick times rejected such a model in flight: "velocity residual
    0.66 m/s per s against 0.20")."""
    models = lossy_flight("preset=px4", loss=0.2, latency_s=0.2, with_ages=True)
    status = models.check_status(1)
    assert "rejected" not in status, status
    assert "confirmed" in status, status
    # The same flight with the fixes taken at their ticks (no ages known: a replay without
    # time stamps) rejects it, as the service did.
    blind = lossy_flight("preset=px4", loss=0.2, latency_s=0.2, with_ages=False)
    assert "rejected" in blind.check_status(1)


def test_a_wrong_model_on_a_lossy_delayed_link_is_still_rejected():
    """An ideal vehicle (no drag) reporting itself as PX4: inverting the default 1 /s drag is
    positive feedback; the check still catches it through the same link."""
    models = lossy_flight("ideal", loss=0.2, latency_s=0.2, with_ages=True)
    assert "rejected" in models.check_status(1)


def test_repeated_fixes_add_no_evidence_either_way():
    """The same fix seen on two ticks spans no time at its sample times: the residuals are
    those of the window without the repeats."""
    rng = np.random.default_rng(1)
    m = 40
    t_seen = DT * np.arange(m + 1)                           # the ticks
    u = rng.uniform(-1, 1, m)
    ages = np.full(m + 1, 0.2)                               # every fix 0.2 s old at its tick
    # A vehicle flying each command from its tick on, sampled 0.2 s before each tick.
    v = acting_integral(t_seen, u, t_seen - ages, 0.0)
    base = check_axis(t_seen, u, v, 1.0, 0.0, 0.0, ages=ages)
    assert base is not None and base.plain_rms < 1e-9         # flies the command: no residual
    # Now every fourth tick sees the previous tick's fix again.
    v2, ages2 = v.copy(), ages.copy()
    for k in range(4, m + 1, 4):
        v2[k], ages2[k] = v2[k - 1], ages2[k - 1] + DT
    again = check_axis(t_seen, u, v2, 1.0, 0.0, 0.0, ages=ages2)
    assert again is not None and again.plain_rms < 0.05
    tick_times = check_axis(t_seen, u, v2, 1.0, 0.0, 0.0)    # the repeats as if fresh
    assert tick_times is not None and tick_times.plain_rms > 5 * again.plain_rms


def test_acting_integral_holds_each_command_from_its_send_time_plus_the_delay():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    u = np.array([1.0, 2.0, 3.0])
    at = np.array([0.05, 0.15, 0.25, 0.35, 0.5])
    got = acting_integral(t, u, at, 0.1)
    # acts from 0.1: before that the first command is taken (negative integral before 0.1).
    np.testing.assert_allclose(got, [-0.05, 0.05, 0.2, 0.45, 0.9], atol=1e-12)
