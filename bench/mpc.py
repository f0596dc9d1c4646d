"""MPC runtime benchmark: the paper's Fig. 7, a naive CasADi baseline, whole-run times.

    python -m bench.mpc [--quick] [--out DIR] [--methods m1,m2]

Every row reports the tails first: max, p99, then the median (the loop's deadline at 10 Hz is
100 ms; the solvers' default budget is 50 ms, MPCConfig.time_budget_s).

1. Fig. 7: per-tick solve time (wall clock around ``FormationMPC.solve``, max, p99 and median over
   the warm-started ticks of a short closed loop on Case 2) against the number of drones (4, 8, 16,
   32), the control horizon (5, 10, 20, 40 with K = max(20, C)) and the number of obstacles
   (0, 4, 8, 16, 32), for every avoidance method. A combination whose first (cold) solve already
   exceeds the probe budget is skipped and reported as such.
2. Baseline: what a user would write first - CasADi ``Opti`` + IPOPT with exact distance
   constraints for every drone pair and every obstacle at every step, the problem rebuilt and
   ``opti.solve()`` called every tick - on Case 2 with N = 4 and N = 8, flown in the same closed
   loop; the speed-up of each method is baseline median / method median.
3. A whole ``case2`` closed-loop run per method (wall clock, including metrics); the paper
   reports 22-30 s per run.
4. Solve tails (issue 12: every tick inside the deadline): whole closed-loop runs as
   ``formation-gcs simulate`` flies them (warm-up before the first tick, the default time budget)
   for case2 polyhedral and penalty-linear, forest polyhedral, case1 explicit and case2 log-barrier:
   median, p95, p99 and max of the wall time per solve, the p99 and max of its CPU time
   (``time.process_time``; on a loaded machine the wall figures include time spent waiting for a
   core, the CPU ones do not), the ticks over the budget and the solver failures.

Writes ``mpc.json`` and ``mpc.png`` (three panels like Fig. 7) into ``--out``. Not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.mpc import AVOIDANCE_METHODS, Cylinder, FormationMPC, FormationSpec, desired_states
from service.scenario import Scenario, load_scenario
from service.simulation import simulate

DRONES = (4, 8, 16, 32)
CONTROL_HORIZONS = (5, 10, 20, 40)
OBSTACLES = (0, 4, 8, 16, 32)


class TimedMPC:
    """FormationMPC with the wall-clock time of every solve recorded."""

    def __init__(self, scenario: Scenario) -> None:
        self.inner = FormationMPC(scenario.mpc, scenario.formation)
        self.times: list[float] = []
        self.failures = 0
        self.obstacle_terms: list[int] = []
        self.pair_terms: list[int] = []

    def reset(self) -> None:
        self.inner.reset()

    def solve(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
              ref_vel: np.ndarray, obstacles: Sequence[Any] = (), warm: Any = None) -> Any:
        t0 = time.perf_counter()
        result = self.inner.solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm=warm)
        self.times.append(time.perf_counter() - t0)
        self.failures += not result.success
        self.obstacle_terms.append(result.n_obstacle_terms)
        self.pair_terms.append(result.n_pair_terms)
        return result


# ----------------------------------------------------------------------------- scenario variants

def _with_drones(base: Scenario, n: int) -> Scenario:
    """Case 2 with n drones on a circle about the reference (spacing kept about 2.8 m)."""
    radius = max(2.0, 2.8 * n / (2 * math.pi))
    angle = np.pi / 4 + 2 * np.pi * np.arange(n) / n
    offsets = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(n)], axis=1)
    spec = FormationSpec(offsets=offsets)
    pos0, _ = base.reference.sample(np.array([0.0]))
    _, v1 = base.reference.sample(np.array([1.0]))
    x0 = np.zeros((n, 6))
    x0[:, :3] = desired_states(spec, pos0, v1)[0, :, :3]
    return dataclasses.replace(base, formation=spec, initial_states=x0)


def _with_obstacles(base: Scenario, m: int, seed: int = 0) -> Scenario:
    """Case 2's fleet with m small static cylinders lining the first 10 m of its path.

    Two rows hug the outside of the drones' tracks (|y| 1.95-2.8 m, tracks at +-1.4 m), so the
    fleet brushes past all of them within the timed ticks: the core leaves out obstacles that
    cannot come into contact within its horizon / trust region, and obstacles further away would
    not be in its problem at all (the tables print the terms that were).
    """
    rng = np.random.default_rng(seed)
    obstacles: list[Cylinder] = []
    for _ in range(20000):
        if len(obstacles) == m:
            break
        x = rng.uniform(1.5, 9.5)
        y = rng.choice([-1.0, 1.0]) * rng.uniform(1.95, 2.8)
        r = rng.uniform(0.15, 0.3)
        if all(math.hypot(x - o.center[0], y - o.center[1]) > r + o.radius + 0.15
               for o in obstacles):
            obstacles.append(Cylinder(id=f"b{len(obstacles)}", center=(x, y), radius=r))
    if len(obstacles) < m:
        raise RuntimeError(f"only {len(obstacles)} of {m} obstacles fit")
    return dataclasses.replace(base, obstacles=tuple(obstacles))


class TailMPC(TimedMPC):
    """TimedMPC built before flight like the service and simulate do (``warm_up``), with the CPU
    time of every solve beside its wall time."""

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        self.cpu_times: list[float] = []

    def warm_up(self, *args: Any, **kwargs: Any) -> Any:
        return self.inner.warm_up(*args, **kwargs)

    def solve(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
              ref_vel: np.ndarray, obstacles: Sequence[Any] = (), warm: Any = None) -> Any:
        c0 = time.process_time()
        result = super().solve(x0, u_prev, ref_pos, ref_vel, obstacles, warm=warm)
        self.cpu_times.append(time.process_time() - c0)
        return result


#: (scenario, method) of the solve-tail runs (issue 12 item 3).
TAIL_RUNS = (("case2", "polyhedral"), ("case2", "penalty-linear"), ("forest", "polyhedral"),
             ("case1", "explicit"), ("case2", "log-barrier"))


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text(encoding="utf-8").split()[:3])
    except OSError:
        return "unknown"


def tails(runs: Sequence[tuple[str, str]]) -> dict[str, Any]:
    """Whole closed-loop runs: wall median / p95 / p99 / max and CPU p99 / max per solve."""
    out: dict[str, Any] = {}
    for name, method in runs:
        scenario = load_scenario(name, avoidance=method)
        load = _load()
        ctrl = TailMPC(scenario)
        result = simulate(scenario, controller=ctrl)
        wall = _stats(ctrl.times, warmup=0)
        cpu = np.asarray(ctrl.cpu_times) * 1e3
        budget_ms = 1e3 * scenario.mpc.solve_budget_s
        entry = {**wall, "cpu_p99_ms": float(np.percentile(cpu, 99)),
                 "cpu_max_ms": float(cpu.max()), "budget_ms": budget_ms,
                 "over_budget": int(np.sum(np.asarray(ctrl.times) * 1e3 > budget_ms)),
                 "failures": ctrl.failures, "completed": result.metrics["completed"],
                 "collisions": result.metrics["collisions"], "load_before": load,
                 "load_after": _load()}
        out[f"{name} {method}"] = entry
        print(f"  {name:>7} {method:>14}: median {entry['median_ms']:.1f} / p95 "
              f"{entry['p95_ms']:.1f} / p99 {entry['p99_ms']:.1f} / max {entry['max_ms']:.1f} ms "
              f"wall, p99 {entry['cpu_p99_ms']:.1f} / max {entry['cpu_max_ms']:.1f} ms CPU; "
              f"{entry['over_budget']} over the {budget_ms:.0f} ms budget, "
              f"{entry['failures']} failures (load {load})", flush=True)
    return out


def _stats(times: list[float], warmup: int) -> dict[str, float]:
    """Tails first: a 10 Hz loop lives by its worst tick (deadline 100 ms at 10 Hz)."""
    ms = np.asarray(times[warmup:] or times, dtype=float) * 1e3
    return {"max_ms": float(ms.max()), "p99_ms": float(np.percentile(ms, 99)),
            "p95_ms": float(np.percentile(ms, 95)), "median_ms": float(np.median(ms)),
            "over_100ms": int(np.sum(ms > 100.0)), "ticks": int(ms.size)}


def _tails(e: dict[str, Any]) -> str:
    return (f"max {e['max_ms']:.1f} / p99 {e['p99_ms']:.1f} / p95 {e['p95_ms']:.1f} / median "
            f"{e['median_ms']:.1f} ms")


def _time_ticks(scenario: Scenario, ticks: int, probe_s: float) -> dict[str, Any]:
    """Max/p99/median per-tick solve time over a short warm-started closed loop, or a skip
    note."""
    ctrl = TimedMPC(scenario)
    pos, vel = scenario.reference.sample(scenario.mpc.dt * np.arange(scenario.mpc.horizon + 1))
    t0 = time.perf_counter()
    ctrl.inner.solve(scenario.initial_states, np.zeros((scenario.n_drones, 3)), pos, vel,
                     scenario.obstacles)
    cold = time.perf_counter() - t0
    if cold > probe_s:
        return {"skipped": f"first solve took {cold:.1f} s (> {probe_s:g} s probe budget)"}
    short = dataclasses.replace(scenario, duration_s=ticks * scenario.mpc.dt)
    result = simulate(short, controller=ctrl)
    out = _stats(ctrl.times, warmup=2)
    out["failures"] = ctrl.failures
    out["collisions"] = result.metrics["collisions"]
    # How much of the fleet/obstacle set each method actually put into its problems.
    out["obstacle_terms_mean"] = float(np.mean(ctrl.obstacle_terms))
    out["pair_terms_mean"] = float(np.mean(ctrl.pair_terms))
    return out


def fig7(methods: list[str], ticks: int, probe_s: float, drones: tuple[int, ...]) -> dict:
    base = load_scenario("case2")
    sweeps: dict[str, dict[str, dict[str, Any]]] = {"drones": {}, "control_horizon": {},
                                                    "obstacles": {}}
    for method in methods:
        b = load_scenario("case2", avoidance=method)
        sweeps["drones"][method] = {}
        for n in drones:
            sweeps["drones"][method][str(n)] = _time_ticks(_with_drones(b, n), ticks, probe_s)
            print(f"  {method:>14}  N = {n:>2}: {_short(sweeps['drones'][method][str(n)])}",
                  flush=True)
        sweeps["control_horizon"][method] = {}
        for c in CONTROL_HORIZONS:
            s = load_scenario("case2", avoidance=method, horizon=max(20, c), control_horizon=c)
            sweeps["control_horizon"][method][str(c)] = _time_ticks(s, ticks, probe_s)
            entry = sweeps["control_horizon"][method][str(c)]
            print(f"  {method:>14}  C = {c:>2}: {_short(entry)}", flush=True)
        sweeps["obstacles"][method] = {}
        for m in OBSTACLES:
            # Twice the ticks: the fleet has to fly past the obstacles while it is timed.
            sweeps["obstacles"][method][str(m)] = _time_ticks(_with_obstacles(b, m), 2 * ticks,
                                                              probe_s)
            print(f"  {method:>14}  M = {m:>2}: {_short(sweeps['obstacles'][method][str(m)])}",
                  flush=True)
    del base
    return sweeps


def _short(entry: dict[str, Any]) -> str:
    if "skipped" in entry:
        return "skipped: " + entry["skipped"]
    return (f"{_tails(entry)} "
            f"({entry['obstacle_terms_mean']:.0f} obstacle / {entry['pair_terms_mean']:.0f} pair "
            "terms per tick)")


# ------------------------------------------------------------------------------ naive baseline

class NaiveOptiMPC:
    """The plain formulation a user writes first: CasADi Opti + IPOPT, rebuilt every tick.

    Same model (Eq. 1), bounds, jerk limit, control horizon and virtual-reference cost (Eq. 6,
    terminal Q_n = qn_scale * Q) as the scenario; exact non-convex distance constraints (Eq. 8)
    for every pair and every (drone, obstacle, step) - prisms by their circumscribed circle, moving
    obstacles predicted with their velocity. No warm start, no structure exploitation.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.s = scenario
        self.times: list[float] = []
        self.failures = 0

    def reset(self) -> None:
        self.times.clear()

    def solve(self, x0: np.ndarray, u_prev: np.ndarray, ref_pos: np.ndarray,
              ref_vel: np.ndarray, obstacles: Sequence[Any] = (), warm: Any = None) -> Any:
        import casadi as ca

        from service.mpc import MPCResult

        t0 = time.perf_counter()
        cfg = self.s.mpc
        lim, w, av = cfg.limits, cfg.weights, cfg.avoidance_params
        n, k_h, c_h, dt = self.s.n_drones, cfg.horizon, cfg.control_horizon, cfg.dt
        desired = desired_states(self.s.formation, ref_pos, ref_vel)  # (K + 1, N, 6)
        opti = ca.Opti()
        x = [opti.variable(6 * n) for _ in range(k_h + 1)]
        u = [opti.variable(3 * n) for _ in range(c_h)]
        uk = [u[min(s, c_h - 1)] for s in range(k_h)]
        opti.subject_to(x[0] == ca.DM(x0.reshape(-1)))
        cost = 0
        q = ca.DM(np.tile(np.r_[[w.q_pos] * 3, [w.q_vel] * 3], n))
        for s in range(k_h):
            nxt = []
            for i in range(n):
                p, v, a = x[s][6 * i:6 * i + 3], x[s][6 * i + 3:6 * i + 6], uk[s][3 * i:3 * i + 3]
                nxt += [p + dt * v + 0.5 * dt * dt * a, v + dt * a]
            opti.subject_to(x[s + 1] == ca.vertcat(*nxt))
            e = x[s + 1] - ca.DM(desired[s + 1].reshape(-1))
            scale = w.qn_scale if s == k_h - 1 else 1.0
            cost += scale * ca.sumsqr(ca.sqrt(q) * e) + w.r * ca.sumsqr(uk[s])
        opti.minimize(cost)
        for s in range(c_h):
            opti.subject_to(opti.bounded(-lim.a_max, u[s], lim.a_max))
            prev = ca.DM(u_prev.reshape(-1)) if s == 0 else u[s - 1]
            opti.subject_to(opti.bounded(-lim.jerk_max * dt, u[s] - prev, lim.jerk_max * dt))
        circles = []
        for o in obstacles:
            if hasattr(o, "radius"):
                circles.append((np.asarray(o.center), o.radius, np.asarray(o.velocity)))
            else:
                verts = np.asarray(o.vertices)
                centre = verts.mean(axis=0)
                circles.append((centre, float(np.linalg.norm(verts - centre, axis=1).max()),
                                np.asarray(o.velocity)))
        d_pair = (2 * av.r_drone + av.margin) ** 2
        for s in range(1, k_h + 1):
            for i in range(n):
                vel_i = x[s][6 * i + 3:6 * i + 6]
                opti.subject_to(opti.bounded(-lim.v_max, vel_i, lim.v_max))
                pi = x[s][6 * i:6 * i + 3]
                for j in range(i + 1, n):
                    opti.subject_to(ca.sumsqr(pi - x[s][6 * j:6 * j + 3]) >= d_pair)
                for centre, radius, velocity in circles:
                    c = centre + velocity * s * dt
                    opti.subject_to(ca.sumsqr(pi[:2] - ca.DM(c))
                                    >= (radius + av.r_drone + av.margin) ** 2)
        for s in range(k_h + 1):
            opti.set_initial(x[s], x0.reshape(-1))
        opti.solver("ipopt", {"print_time": False},
                    {"print_level": 0, "max_iter": 200, "sb": "yes"})
        try:
            sol = opti.solve()
            ok = True
            u_val = np.array([sol.value(uk[s]) for s in range(k_h)]).reshape(k_h, n, 3)
            x_val = np.array([sol.value(x[s]) for s in range(k_h + 1)]).reshape(k_h + 1, n, 6)
        except RuntimeError:
            ok = False
            self.failures += 1
            u_val = np.zeros((k_h, n, 3))
            x_val = np.repeat(x0[None], k_h + 1, axis=0)
        elapsed = time.perf_counter() - t0
        self.times.append(elapsed)
        return MPCResult(success=ok, status="ipopt" if ok else "ipopt failed", method="naive-opti",
                         u=u_val, x=x_val, cost=math.nan, solve_time_s=elapsed, build_time_s=0.0,
                         iterations=0, n_obstacle_terms=n * len(circles),
                         n_pair_terms=n * (n - 1) // 2, dt=dt)


def baseline(methods: list[str], ticks: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for n in (4, 8):
        scenario = _with_drones(load_scenario("case2"), n)
        short = dataclasses.replace(scenario, duration_s=ticks * scenario.mpc.dt)
        naive = NaiveOptiMPC(short)
        simulate(short, controller=naive)
        entry: dict[str, Any] = {"naive-opti": {**_stats(naive.times, warmup=0),
                                                "failures": naive.failures}}
        for method in methods:
            s = dataclasses.replace(short, mpc=dataclasses.replace(short.mpc, avoidance=method))
            ctrl = TimedMPC(s)
            simulate(s, controller=ctrl)
            stats = _stats(ctrl.times, warmup=2)
            stats["speedup"] = entry["naive-opti"]["median_ms"] / stats["median_ms"]
            entry[method] = stats
        out[str(n)] = entry
        line = ", ".join(f"{m} x{entry[m]['speedup']:.0f}" for m in methods)
        print(f"  N = {n}: naive Opti+IPOPT {_tails(entry['naive-opti'])}; median "
              f"speed-up: {line}", flush=True)
        for method in methods:
            print(f"    {method:>14}: {_tails(entry[method])}", flush=True)
    return out


def whole_runs(methods: list[str]) -> dict[str, Any]:
    out = {}
    for method in methods:
        scenario = load_scenario("case2", avoidance=method)
        t0 = time.perf_counter()
        result = simulate(scenario)
        wall = time.perf_counter() - t0
        times = result.solve_times_s[np.isfinite(result.solve_times_s)]
        out[method] = {**_stats(list(times), warmup=0), "wall_s": wall,
                       "completed": result.metrics["completed"],
                       "collisions": result.metrics["collisions"],
                       "ticks": result.metrics["ticks"]}
        print(f"  {method:>14}: {_tails(out[method])}; {wall:.2f} s for "
              f"{result.metrics['ticks']} ticks (completed {result.metrics['completed']}, "
              f"collisions {result.metrics['collisions']})", flush=True)
    return out


# ------------------------------------------------------------------------------------ output

def _table(title: str, sweep: dict[str, dict[str, dict[str, Any]]], key: str) -> str:
    methods = list(sweep)
    xs = list(next(iter(sweep.values()))) if sweep else []
    head = f"{key:>6} | " + " | ".join(f"{m:>24}" for m in methods)
    lines = [title, head, "-" * len(head)]
    for x in xs:
        cells = []
        for m in methods:
            e = sweep[m][x]
            tails = f"{e['max_ms']:>7.1f} /{e['p99_ms']:>6.1f} /{e['median_ms']:>6.1f} ms" \
                if "skipped" not in e else ""
            cells.append(f"{'skipped':>24}" if "skipped" in e else tails)
        lines.append(f"{x:>6} | " + " | ".join(cells))
    lines.append("(max / p99 / median per tick; skipped = first solve over the probe budget)")
    return "\n".join(lines)


def plot(sweeps: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    panels = (("drones", "number of drones N"), ("control_horizon", "control horizon C"),
              ("obstacles", "number of obstacles M"))
    for ax, (key, label) in zip(axes, panels, strict=True):
        for method, entries in sweeps[key].items():
            pts = [(float(x), e["median_ms"], e["max_ms"]) for x, e in entries.items()
                   if "skipped" not in e]
            if not pts:
                continue
            x, med, top = map(np.array, zip(*pts, strict=True))
            ax.plot(x, med, "o-", label=method)
            ax.fill_between(x, med, top, alpha=0.15)
        ax.set_xlabel(label)
        ax.set_ylabel("solve time per tick (ms)")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 7: MPC runtime (Case 2, median; band up to the max)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.mpc",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer ticks, tighter skip budget")
    parser.add_argument("--out", type=Path, default=Path("bench/results"),
                        help="output directory (default bench/results)")
    parser.add_argument("--methods", default=",".join(AVOIDANCE_METHODS),
                        help="comma-separated avoidance methods")
    args = parser.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in methods if m not in AVOIDANCE_METHODS]
    if unknown:
        parser.error(f"unknown method(s) {unknown}; known: {', '.join(AVOIDANCE_METHODS)}")
    ticks, probe_s = (8, 0.5) if args.quick else (40, 3.0)
    drones = DRONES[:3] if args.quick else DRONES
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    print(f"Fig. 7 sweeps ({ticks} ticks each, first 2 excluded as warm-up):", flush=True)
    sweeps = fig7(methods, ticks, probe_s, drones)
    if args.quick:
        print(f"  (--quick: N = 32 not run; probe budget {probe_s:g} s)")
    print("\nnaive CasADi Opti + IPOPT baseline, rebuilt every tick (case2):", flush=True)
    base = baseline(methods, ticks=6 if args.quick else 30)
    print("\nwhole case2 closed loop per method:", flush=True)
    whole = [m for m in methods if m == "polyhedral"] if args.quick else methods
    if args.quick:
        print(f"  (--quick: only {', '.join(whole) or 'none'}; the NLP methods take "
              "tens of seconds per run - see the full benchmark)")
    runs = whole_runs(whole)
    print("\nsolve tails, whole runs with warm-up and the default time budget:", flush=True)
    tail_runs = [r for r in TAIL_RUNS if r[1] in methods]
    if args.quick:
        tail_runs = [r for r in tail_runs if r[0] == "case2" and r[1] != "log-barrier"]
        print("  (--quick: case2 QP methods only)")
    tail = tails(tail_runs)
    print()
    print(_table("solve time vs number of drones (Fig. 7a)", sweeps["drones"], "N"))
    print(_table("\nsolve time vs control horizon, K = max(20, C) (Fig. 7b)",
                 sweeps["control_horizon"], "C"))
    print(_table("\nsolve time vs number of obstacles (Fig. 7c)", sweeps["obstacles"], "M"))
    report = {"quick": args.quick, "ticks": ticks, "probe_budget_s": probe_s, "fig7": sweeps,
              "baseline": base, "case2_runs": runs, "tails": tail,
              "elapsed_s": time.perf_counter() - t_start}
    (args.out / "mpc.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    plot(sweeps, args.out / "mpc.png")
    print(f"\nwrote {args.out / 'mpc.json'} and {args.out / 'mpc.png'} "
          f"({report['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
