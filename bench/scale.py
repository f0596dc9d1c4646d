"""Scale bench: per-tick wall time and outcomes against the fleet size, for every controller.

    python -m bench.scale [--quick] [--sizes 4,16,32,64,128] [--runs centralized,local,process,ray]
                          [--duration S] [--workers W] [--centralized-max N] [--live]
    python -m bench.scale --scenario swarm64,forest [--runs ...] [--duration S] [--repeat R]

For N = 4, 16, 32, 64, 128 drones (grids of 2x2, 4x4, 4x8, 8x8, 8x16 at 3 m, the swarm64 recipe:
a seeded cylinder field as dense as swarm64's, scaled with the formation's width, and four
crossing obstacles) it flies ``--duration`` simulated seconds in closed loop
(service.simulation.simulate, the code ``formation-gcs simulate`` runs) with

* ``centralized``: one FormationMPC for the whole fleet (skipped above ``--centralized-max``,
  default 64: at 128 drones one QP of ~7,700 variables and ~16,000 pair rows takes minutes to
  build and a tick takes seconds on this machine, which says enough);
* ``local``: the distributed MPC, every vehicle's QP in this process;
* ``process``: the same on ``--workers`` worker processes;
* ``ray``: the same on ``--workers`` Ray actors of a local Ray instance
  (``ray.init(num_cpus=W)``; skipped, saying so, where ray is not installed).

Per run: tick wall time median / p95 / p99 / max (ms), slowest vehicle per tick (median),
formation error RMS, continuous-time minimum separation, collisions, solver failures, for
ray the bytes pickled to the actors per tick (and back), and the CPU time of a tick: this
process's (``cpu``, median; the local engine's whole tick, the coordinator's otherwise) and the
process engine's workers' (``wcpu``, summed over them, mean per tick) - on a shared machine the
CPU time is the figure the others' load does not inflate. A JSON (artifacts/bench_scale.json) and
a plot of tick time and bytes against N (artifacts/bench_scale.png, ``--plot``) are written.

``--scenario NAME[,NAME]``: fly the named scenarios (swarm64, swarm128, forest, ...) as
``formation-gcs simulate NAME --controller ... --engine ...`` does, for their whole duration
unless ``--duration`` is given, each run ``--repeat`` times in turn (centralized, local, ...,
centralized, local, ...), so that a comparison is made back to back under the same load.

``--live``: ``formation-gcs serve --stub 64 --scenario swarm64 --controller distributed`` (engine
``--live-engine``, default local) with the mission started, and the dashboard's frame rate in
headless Chromium while it flies (bench/dashboard.py's measurement), plus the service's tick
metrics. Needs Debian's chromium.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
GRIDS = {4: (2, 2), 16: (4, 4), 32: (4, 8), 64: (8, 8), 128: (8, 16)}
RUNS = ("centralized", "local", "process", "ray")
SPACING_M = 3.0

SCENARIO = """
description = "bench.scale: {n} drones in a {rows}x{cols} grid, {count} cylinders, 4 crossers"
duration_s = {duration}
goal_tolerance_m = 0.75
seed = 11

[mpc]
dt = 0.1
horizon = 20
control_horizon = 10
formation = "virtual"
avoidance = "polyhedral"

[mpc.limits]
a_max = 3.0
v_max = 3.0

[mpc.weights]
q_pos = 1.0
q_vel = 0.3
r = 0.2

[mpc.avoidance_params]
r_drone = 0.3
margin = 0.2
sensing_range = 10.0

[formation]
shape = "grid"
rows = {rows}
cols = {cols}
spacing = {spacing}

[reference]
kind = "waypoints"
waypoints = [[0.0, 0.0, -10.0], [80.0, 0.0, -10.0]]
speed = 1.5
accel = 0.8

[obstacle_field]
count = {count}
x_range = [{x0}, 60.0]
y_range = [{y_lo}, {y_hi}]
radius_range = [0.3, 0.6]
min_gap = 2.4
keep_clear = [[0.0, 0.0, {clear}], [80.0, 0.0, {clear}]]
{crossers}
"""

CROSSER = """
[[obstacles]]
kind = "cylinder"
id = "{name}"
center = [{x}, {y}]
radius = 0.5
velocity = [0.0, {vy}]
"""


def scenario_text(n: int, duration_s: float) -> str:
    """The swarm64 recipe for ``n`` drones: field density of swarm64, width of the grid."""
    rows, cols = GRIDS[n]
    half_width = (cols - 1) * SPACING_M / 2.0
    half_depth = (rows - 1) * SPACING_M / 2.0
    y_hi = half_width + 3.5
    # swarm64: 30 cylinders on 40 m x 28 m.
    count = max(4, round(30 * (40.0 * 2 * y_hi) / (40.0 * 28.0)))
    crossers = "".join(
        CROSSER.format(name=name, x=x, y=sign * (y_hi + 7.0 + k * 5.0), vy=-sign * 1.0)
        for k, (name, x, sign) in enumerate(
            [("crosser-n1", 30.0, 1), ("crosser-s1", 38.0, -1),
             ("crosser-n2", 48.0, 1), ("crosser-s2", 56.0, -1)])
    )
    return SCENARIO.format(n=n, rows=rows, cols=cols, count=count, duration=duration_s,
                           spacing=SPACING_M, x0=max(20.0, half_depth + 6.0),
                           y_lo=-y_hi, y_hi=y_hi, clear=half_width + 4.0, crossers=crossers)


def load(n: int, duration_s: float, workdir: Path) -> Any:
    from service.scenario import load_scenario

    path = workdir / f"scale{n}.toml"
    path.write_text(scenario_text(n, duration_s))
    return load_scenario(path)


def pct(values: np.ndarray, q: float) -> float:
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if values.size else math.nan


def _children_cpu_s() -> dict[int, float]:
    """CPU seconds (user + system) of this process's worker processes (the process engine's),
    from /proc; empty where there is none or no /proc. Ray's actors are not children."""
    import multiprocessing

    out: dict[int, float] = {}
    for child in multiprocessing.active_children():
        try:
            with open(f"/proc/{child.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(child.pid or 0)] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def fly(scenario: Any, run: str, workers: int) -> dict[str, Any]:
    """One closed-loop run; the figures of the module docstring."""
    from service.simulation import make_controller, simulate

    t_build = time.perf_counter()
    if run == "centralized":
        ctrl = make_controller(scenario, "centralized")
    else:
        ctrl = make_controller(scenario, "distributed", engine=run, workers=workers)
    build_s = time.perf_counter() - t_build
    agent_max: list[float] = []
    cpu: list[float] = []
    solve = ctrl.solve
    workers_now = _children_cpu_s()

    def timed(*args: Any, **kwargs: Any) -> Any:  # the slowest vehicle of every tick
        c0 = time.process_time()
        result = solve(*args, **kwargs)
        cpu.append(time.process_time() - c0)
        times = getattr(result, "agent_solve_times_s", None)
        if times is not None and len(times):
            agent_max.append(float(np.max(times)))
        return result

    ctrl.solve = timed  # type: ignore[method-assign]
    t0 = time.perf_counter()
    try:
        result = simulate(scenario, controller=ctrl)
        engine = getattr(ctrl, "engine", None)
        sent = getattr(engine, "bytes_sent", None)
        received = getattr(engine, "bytes_received", None)
        ticks = getattr(engine, "ticks", 0)
        worker_cpu = {pid: c - workers_now.get(pid, 0.0) for pid, c in _children_cpu_s().items()}
    finally:
        close = getattr(ctrl, "close", None)
        if close is not None:
            close()
    wall_s = time.perf_counter() - t0
    ms = 1e3 * result.solve_times_s
    m = result.metrics
    out: dict[str, Any] = {
        "n": scenario.n_drones, "run": run, "workers": workers if run in ("process", "ray") else 1,
        "ticks": len(ms), "build_s": round(build_s, 2), "wall_s": round(wall_s, 1),
        "tick_ms_median": pct(ms, 50), "tick_ms_p95": pct(ms, 95), "tick_ms_p99": pct(ms, 99),
        "tick_ms_max": pct(ms, 100),
        "agent_ms_max_median": (1e3 * float(np.median(agent_max))) if agent_max else None,
        # CPU time: what the load of other work on the machine does not inflate (much).
        "tick_cpu_ms_median": pct(1e3 * np.array(cpu), 50),
        "worker_cpu_ms_per_tick": (1e3 * sum(worker_cpu.values()) / len(cpu)
                                   if worker_cpu and cpu else None),
        "formation_rms_m": m["formation_error_rms_m"], "min_separation_m": m["min_separation_m"],
        "min_clearance_m": m["min_clearance_m"], "collisions": m["collisions"],
        "solver_failures": m["solver_failures"], "completed": m["completed"],
    }
    if sent is not None and ticks:
        out["bytes_per_tick_sent"] = sent / ticks
        out["bytes_per_tick_received"] = received / ticks
    return out


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for run in RUNS:
        pts = sorted((r["n"], r) for r in rows if r["run"] == run and "tick_ms_median" in r)
        if not pts:
            continue
        ns = [n for n, _ in pts]
        line, = ax.plot(ns, [r["tick_ms_median"] for _, r in pts], "o-", label=f"{run} median")
        ax.plot(ns, [r["tick_ms_p95"] for _, r in pts], "--", color=line.get_color(),
                label=f"{run} p95")
        if run == "ray":
            bx.plot(ns, [r.get("bytes_per_tick_sent", math.nan) / 1e3 for _, r in pts], "o-",
                    label="to the actors")
            bx.plot(ns, [r.get("bytes_per_tick_received", math.nan) / 1e3 for _, r in pts],
                    "s--", label="back")
    ax.axhline(100.0, color="grey", lw=0.8, ls=":", label="10 Hz tick")
    ax.set(xscale="log", yscale="log", xlabel="drones N", ylabel="tick wall time (ms)",
           title="per-tick wall time")
    ax.legend(fontsize=7, ncol=2)
    bx.set(xlabel="drones N", ylabel="kB per tick", title="ray engine: pickled bytes per tick")
    if bx.lines:
        bx.legend(fontsize=8)
    fig.suptitle(f"bench.scale ({os.cpu_count()} cores, load average "
                 f"{os.getloadavg()[0]:.1f} at the end)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def live(engine: str, seconds: float, workdir: Path) -> dict[str, Any]:
    """swarm64 flown live by the service on 64 stubs; dashboard fps while it flies."""
    import httpx

    sys.path.insert(0, str(REPO / "tests"))
    import web_support as ws

    from bench.dashboard import measure_fps

    extra = ["--controller", "distributed", "--engine", engine]
    served = ws.start_service(workdir, stubs=64, scenario="swarm64", time_scale=1.0,
                              extra=extra, timeout_s=240.0)
    try:
        r = httpx.post(served.base_url + "/api/mission/start", timeout=30)
        r.raise_for_status()
        t0 = time.monotonic()
        while httpx.get(served.base_url + "/api/mission", timeout=30).json()["state"] != "flying":
            if time.monotonic() - t0 > 240:
                raise SystemExit("swarm64 live: never flying")
            time.sleep(1.0)
        with ws.chromium_browser() as browser:
            fps = measure_fps(browser, served.base_url + "/", seconds, 64)
        metrics = httpx.get(served.base_url + "/api/metrics", timeout=30).json()
        mission = httpx.get(served.base_url + "/api/mission", timeout=30).json()
    finally:
        ws.stop(served)
    return {"engine": engine, "fps": fps, "mission_state": mission["state"],
            "progress": mission["progress"],
            "metrics": {k: metrics.get(k) for k in ("ticks", "solve_ms", "late_solves",
                                                    "solver_failures", "fallbacks", "collisions",
                                                    "min_separation_m", "tick_period_ms")}}


def _print_row(label: str, row: dict[str, Any]) -> None:
    kb = row.get("bytes_per_tick_sent")
    agent = row["agent_ms_max_median"]
    print(f"{label:>12} {row['run']:<12} {row['tick_ms_median']:7.1f} {row['tick_ms_p95']:7.1f} "
          f"{row['tick_ms_p99']:7.1f} {row['tick_ms_max']:7.1f} "
          f"{(agent if agent is not None else math.nan):6.1f} "
          f"{row['formation_rms_m']:6.3f} {row['min_separation_m']:6.2f} "
          f"{row['collisions']:>4} {row['solver_failures']:>4} "
          f"{(kb / 1e3 if kb else math.nan):8.1f} {row['tick_cpu_ms_median']:6.1f} "
          f"{row['worker_cpu_ms_per_tick'] or math.nan:6.1f} {row['load']:5.1f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="4,16,32,64,128",
                   help="comma-separated N (of 4,16,32,64,128)")
    p.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated of {', '.join(RUNS)}")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds per run (default 20; a --scenario's own)")
    p.add_argument("--scenario", default="",
                   help="comma-separated scenario names to fly instead of the --sizes grid")
    p.add_argument("--repeat", type=int, default=1, help="--scenario: rounds of the runs")
    p.add_argument("--quick", action="store_true", help="N = 4, 16, 64 for 6 s each")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--centralized-max", type=int, default=64, dest="centralized_max")
    p.add_argument("--out", type=Path, default=REPO / "artifacts" / "bench_scale.json")
    p.add_argument("--plot", type=Path, default=REPO / "artifacts" / "bench_scale.png")
    p.add_argument("--live", action="store_true", help="also fly swarm64 live, dashboard fps")
    p.add_argument("--live-only", action="store_true", dest="live_only")
    p.add_argument("--live-engine", default="local", choices=("local", "process", "ray"))
    p.add_argument("--live-seconds", type=float, default=20.0)
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    if args.quick:
        sizes, args.duration = [4, 16, 64], 6.0
    named = [name for name in args.scenario.split(",") if name]
    if named:
        sizes = []
    elif args.duration is None:
        args.duration = 20.0
    runs = [r for r in args.runs.split(",") if r]
    for n in sizes:
        if n not in GRIDS:
            p.error(f"--sizes: {n} is not one of {sorted(GRIDS)}")
    for r in runs:
        if r not in RUNS:
            p.error(f"--runs: {r!r} is not one of {', '.join(RUNS)}")
    report: dict[str, Any] = {"cores": os.cpu_count(), "load_start": os.getloadavg(),
                              "duration_s": args.duration, "workers": args.workers, "rows": [],
                              "skipped": []}
    workdir = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    if "ray" in runs and not args.live_only:
        from service.engines import ray_available

        if ray_available():
            import ray

            ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        else:
            runs.remove("ray")
            report["skipped"].append({"run": "ray", "why": "ray is not installed "
                                      "(pip install -e '.[cluster]')"})
    per_run = "the scenario's duration" if args.duration is None else f"{args.duration:g} s"
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; "
          f"{per_run} per run", flush=True)
    print(f"{'N':>12} {'run':<12} {'median':>7} {'p95':>7} {'p99':>7} {'max':>7} {'agent':>6} "
          f"{'rms':>6} {'minsep':>6} {'coll':>4} {'fail':>4} {'kB/tick':>8} {'cpu':>6} "
          f"{'wcpu':>6} {'load':>5}", flush=True)
    for name in named if not args.live_only else []:
        from service.scenario import load_scenario

        scenario = (load_scenario(name) if args.duration is None
                    else load_scenario(name, duration_s=args.duration))
        for round_ in range(args.repeat):
            for run in runs:
                row = fly(scenario, run, args.workers)
                row.update(scenario=name, round=round_ + 1, load=os.getloadavg()[0])
                report["rows"].append(row)
                _print_row(f"{name}:{row['n']}", row)
    for n in sizes if not args.live_only else []:
        scenario = load(n, args.duration, workdir)
        for run in runs:
            if run == "centralized" and n > args.centralized_max:
                why = (f"N = {n} > --centralized-max {args.centralized_max}: one QP of "
                       f"{n * 60} variables and every pair's rows; minutes to build")
                report["skipped"].append({"n": n, "run": run, "why": why})
                print(f"{n:>4} {run:<12} skipped: {why}", flush=True)
                continue
            row = fly(scenario, run, args.workers)
            row["load"] = os.getloadavg()[0]
            report["rows"].append(row)
            _print_row(str(n), row)
    if args.live or args.live_only:
        report["live"] = live(args.live_engine, args.live_seconds, workdir)
        lv = report["live"]
        print(f"live swarm64 ({lv['engine']}): dashboard {lv['fps']['fps']:.1f} fps, ws "
              f"{lv['fps']['ws_hz']:.1f} Hz, mission {lv['mission_state']}; "
              f"service metrics {json.dumps(lv['metrics'])}", flush=True)
    report["load_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float))
    grid = [r for r in report["rows"] if "scenario" not in r]
    if grid:
        plot(grid, args.plot)
        print(f"wrote {args.out} and {args.plot}")
    else:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
