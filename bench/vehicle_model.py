"""Case 2 through the service against the honest stubs, with and without the vehicle model.

    python -m bench.vehicle_model [--autopilot px4|ardupilot] [--time-scale 2] [--runs 1]
                                  [--model on|off|both] [--hold-s 10] [--ideal] [--json]
                                  [--no-state-estimation]
    python -m bench.vehicle_model --offline [--autopilot px4|ardupilot]

Starts the stubs (their measured response by default: PX4 open loop against drag with dead
time, drift and a noisy reported velocity; ArduCopter jerk-limited with overshoot) and the
service in-process (service.testing.running_service), flies case2 by REST and samples every
tick: the loop's formation error (mean distance to the slots) while ``flying`` from 3 s after
the start (``flying``), and of those the ticks where the reference moves at its cruise speed
(since 2 s and for 1 s more) and the formation centre is more than ``CLEAR_M`` from every
obstacle's edge (``cruise``: not assembling, turning or stopping, and not deliberately
deformed to pass an obstacle, which happens with any vehicle, ideal ones included), and the
vehicles'
*true* horizontal speed while ``holding`` from 3 s after the reference ended (hold drift).
Prints RMS / median / p99 / max per run, the late solves, and the identified response models.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from service.config import ServiceConfig
from service.testing import running_service

SETTLE_S = 3.0
CRUISE_SPEED_FRACTION = 0.9
STEADY_BEFORE_S = 2.0   # cruise: at cruise speed for this long already ...
STEADY_AFTER_S = 1.0    # ... and for this long still (not joining, not braking for a corner)
CLEAR_M = 4.5       # formation radius 2 m + 2.5 m: no drone of the square is avoiding anything


def obstacle_distance(ref: list[float], obstacles: list[Any]) -> float:
    """Horizontal distance from the formation centre to the nearest obstacle edge."""
    best = math.inf
    for rec in obstacles:
        if rec.kind == "cylinder" and rec.center is not None:
            d = math.hypot(ref[0] - rec.center[0], ref[1] - rec.center[1]) - (rec.radius or 0.0)
        elif rec.vertices:
            d = min(math.hypot(ref[0] - v[0], ref[1] - v[1]) for v in rec.vertices)
        else:
            continue
        best = min(best, d)
    return best


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, math.ceil(q * len(s)) - 1)] if s else math.nan


async def fly_case2(autopilot: str, model: bool, time_scale: float, hold_s: float,
                    stub: dict[str, Any] | None = None, record_dir: Path | None = None,
                    cruise_s: float | None = None, estimation: bool = True) -> dict[str, Any]:
    """Fly case2 once; ``cruise_s``: stop after this many cruise ticks' worth of seconds."""
    cfg = ServiceConfig(scenario="case2", time_scale=time_scale, vehicle_model=model,
                        state_estimation=estimation,
                        record=False, record_dir=record_dir or Path(tempfile.mkdtemp()))
    flying: list[float] = []
    candidates: list[tuple[float, float, float, float]] = []
    series: list[tuple[float, str, list[float] | None, float | None, str | None]] = []
    cruise: list[float] = []
    hold: list[float] = []
    async with running_service(cfg, count=4, autopilots=[autopilot] * 4,
                               stub_overrides=stub or {}) as svc, httpx.AsyncClient(
            base_url=svc.base_url, timeout=10) as c:
        rt = svc.runtime
        marks: dict[str, float] = {}

        def sample(report: Any) -> None:
            state = rt.mission.state.value if rt.mission else "idle"
            m = rt.loop.metrics
            if state not in marks:
                marks[state] = report.t
            since = report.t - marks[state]
            series.append((report.t, state, report.ref_position, m.formation_error_m,
                           report.source))
            if state == "flying" and since >= SETTLE_S and m.formation_error_m is not None:
                flying.append(m.formation_error_m)
                if report.ref_position is not None and report.ref_velocity is not None:
                    speed = math.sqrt(sum(x * x for x in report.ref_velocity))
                    clear = obstacle_distance(report.ref_position, report.obstacles)
                    candidates.append((report.t, speed, clear, m.formation_error_m))
            elif state == "holding" and since >= SETTLE_S:
                hold.extend(math.hypot(v.state.velocity[0], v.state.velocity[1])
                            for v in svc.fleet.vehicles)

        original = rt.loop.on_tick

        def on_tick(report: Any) -> None:
            sample(report)
            original(report)

        rt.loop.on_tick = on_tick
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            vs = (await c.get("/api/fleet")).json()["vehicles"]
            if len(vs) >= 4 and all(v["position"] is not None for v in vs):
                break
            await asyncio.sleep(0.1)
        r = await c.put("/api/mission", json={"type": "case2", "altitude_m": 10})
        r.raise_for_status()
        (await c.post("/api/mission/start")).raise_for_status()
        deadline = time.monotonic() + (120.0 + hold_s) / time_scale + 60.0
        while time.monotonic() < deadline:
            await asyncio.sleep(0.1)
            now = rt.loop.now()
            if "holding" in marks and now - marks["holding"] >= SETTLE_S + hold_s:
                break
            if cruise_s is not None and len(cruise) >= cruise_s * cfg.tick_hz:
                break
            if rt.mission.state.value in ("aborted", "idle") and "flying" in marks:
                break
            if "flying" in marks and now - marks["flying"] > 90.0:
                break       # a flight that never reaches its goal (no model, ArduPilot)
        fleet = (await c.get("/api/fleet")).json()["vehicles"]
        metrics = (await c.get("/api/metrics")).json()

    # Cruise: the reference at its cruise speed (not starting, turning or stopping) and the
    # formation clear of every obstacle.
    top = max((c[1] for c in candidates), default=0.0)
    fast = [c[0] for c in candidates if c[1] >= CRUISE_SPEED_FRACTION * top]
    slow = [c[0] for c in candidates if c[1] < CRUISE_SPEED_FRACTION * top]
    for t, _, clear, e in candidates:
        steady = (bool(fast) and t >= fast[0] + STEADY_BEFORE_S
                  and not any(t - STEADY_BEFORE_S <= ts <= t + STEADY_AFTER_S for ts in slow))
        if steady and clear > CLEAR_M:
            cruise.append(e)

    def rms(xs: list[float]) -> float | None:
        return math.sqrt(statistics.fmean(x * x for x in xs)) if xs else None

    return {
        "autopilot": autopilot, "model": model, "estimation": estimation,
        "time_scale": time_scale,
        "flying_rms_m": rms(flying), "flying_max_m": max(flying) if flying else None,
        "cruise_samples": len(cruise),
        "cruise_rms_m": rms(cruise),
        "cruise_median_m": statistics.median(cruise) if cruise else None,
        "cruise_p99_m": _pct(cruise, 0.99) if cruise else None,
        "cruise_max_m": max(cruise) if cruise else None,
        "hold_mean_speed": statistics.fmean(hold) if hold else None,
        "hold_max_speed": max(hold) if hold else None,
        "collisions": metrics.get("collisions"),
        "late_solves": metrics.get("late_solves"),
        "models": {v["id"]: v.get("response_model") for v in fleet},
        "series": series,
    }


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m bench.vehicle_model", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--time-scale", type=float, default=2.0)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--model", choices=("on", "off", "both"), default="both")
    p.add_argument("--hold-s", type=float, default=10.0)
    p.add_argument("--ideal", action="store_true", help="stubs with the ideal lag")
    p.add_argument("--no-state-estimation", action="store_false", dest="estimation",
                   help="plan from the reported velocities (service/control/estimation.py off)")
    p.add_argument("--json", action="store_true", help="print the identified models too")
    p.add_argument("--offline", action="store_true",
                   help="instead: simulate case2 against the response model, (a) vs (b)")
    args = p.parse_args()
    if args.offline:
        for name, row in offline_compare(args.autopilot).items():
            figures = " ".join(f"{k}={v:.3f}" for k, v in row.items())
            print(f"{args.autopilot} {name:20s} {figures}")
        return
    modes = {"on": [True], "off": [False], "both": [False, True]}[args.model]
    stub = {"ideal": True} if args.ideal else {}
    for model in modes:
        for run in range(args.runs):
            out = asyncio.run(fly_case2(args.autopilot, model, args.time_scale, args.hold_s,
                                        stub, estimation=args.estimation))
            models = out.pop("models")
            out.pop("series")
            print(f"run {run} " + " ".join(
                f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in out.items()),
                flush=True)
            if args.json:
                print(json.dumps(models, indent=1))


if __name__ == "__main__":
    main()


def offline_compare(response: str = "px4") -> dict[str, dict[str, float]]:
    """``formation-gcs simulate case2`` against the stub's response model (no service, no load):
    (0) the double-integrator MPC as is, (a) inverting gain and drag in the setpoint mapping,
    (b) the MPC's own (A, B) with the drag modelled. Cruise as in ``fly_case2``."""
    from dataclasses import replace

    import numpy as np

    from service.control.identification import DEFAULTS
    from service.mpc import FormationMPC
    from service.mpc.model import double_integrator
    from service.mpc.obstacles import at_time
    from service.scenario import load_scenario
    from service.simulation import closed_loop
    from service.simulation.plant import Plant, PlantConfig

    base = load_scenario("case2")
    scenario = replace(base, plant=PlantConfig(response=response))
    axes = DEFAULTS[response]
    gain = np.array([a.gain for a in axes])
    drag = np.array([a.drag_per_s for a in axes])
    dt = scenario.mpc.dt

    class InvertingPlant(Plant):
        def step(self, u: np.ndarray) -> np.ndarray:
            v = self.measure()[:, 3:]
            return super().step((np.asarray(u) + drag * v) / gain)

    def drag_model() -> tuple[np.ndarray, np.ndarray]:
        a, b = double_integrator(dt)
        for i in range(3):
            d, k = drag[i], gain[i]
            if d <= 0.0:
                b[:, i] *= k
                continue
            e = math.exp(-d * dt)
            a[i, 3 + i] = (1.0 - e) / d
            a[3 + i, 3 + i] = e
            b[i, i] = k * (dt - (1.0 - e) / d) / d
            b[3 + i, i] = k * (1.0 - e) / d
        return a, b

    def cruise_rms(result: Any) -> tuple[float, float]:
        err = np.linalg.norm(result.states[:, :, :3] - result.desired, axis=2).mean(axis=1)
        ref_v = np.gradient(result.reference, dt, axis=0)
        speed = np.linalg.norm(ref_v, axis=1)
        keep = []
        for k, t in enumerate(result.times):
            clear = math.inf
            for o in scenario.obstacles:
                now = at_time(o, float(t))
                center = getattr(now, "center", None)
                if center is not None:
                    d = math.hypot(*(np.asarray(result.reference[k][:2]) - np.asarray(center)[:2]))
                    clear = min(clear, d - float(getattr(now, "radius", 0.0)))
                else:
                    verts = np.asarray(now.vertices)[:, :2]
                    clear = min(clear, float(np.min(np.linalg.norm(
                        verts - result.reference[k][:2], axis=1))))
            keep.append(speed[k] >= CRUISE_SPEED_FRACTION * speed.max() and clear > CLEAR_M)
        e = err[np.array(keep)]
        return float(np.sqrt(np.mean(e * e))), float(result.metrics["formation_error_rms_m"])

    out: dict[str, dict[str, float]] = {}
    runs = {"none": (None, Plant), "(a) invert": (None, InvertingPlant),
            "(b) drag in (A, B)": (drag_model(), Plant)}
    for name, (model, plant_cls) in runs.items():
        closed_loop.Plant = plant_cls  # type: ignore[misc]
        try:
            ctrl = FormationMPC(scenario.mpc, scenario.formation, model=model)
            result = closed_loop.simulate(scenario, controller=ctrl)
        finally:
            closed_loop.Plant = Plant  # type: ignore[misc]
        cruise, whole = cruise_rms(result)
        out[name] = {"cruise_rms_m": cruise, "flight_rms_m": whole,
                     "collisions": float(result.metrics.get("collisions", 0))}
    return out
