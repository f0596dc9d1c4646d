"""The ``formation-gcs`` console script.

Sub-commands are registered by adder functions listed in :data:`COMMANDS`; each adder receives
the argparse sub-parsers object, creates its parser and sets ``handler`` (or ``func``) to a
function ``(args) -> int``. Another module adds a sub-command by writing such an adder and
appending it to ``COMMANDS`` - nothing else here changes. ``serve`` and ``replay`` come from
``service.serve_cli`` this way.

Exit codes: 0 success (for ``simulate``: completed with no collision), 1 the run did not
complete or collided, 2 bad usage (unknown scenario or method, invalid option values).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["COMMANDS", "EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "build_parser", "main"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
DESCRIPTION = "Fly a drone fleet in formation, collision-free, with one centralized MPC."

SubParsers = Any  # argparse._SubParsersAction is private


class UsageError(Exception):
    """Bad command-line input: printed as one line, exit code 2."""


# ---------------------------------------------------------------------------------- simulate

_ROWS: tuple[tuple[str, str, str], ...] = (
    ("completed", "completed", ""),
    ("collisions", "collisions", "events"),
    ("min_separation_m", "min separation", "m"),
    ("min_clearance_m", "min clearance", "m"),
    ("formation_join_s", "formation joined at", "s"),
    ("formation_error_rms_m", "formation error (RMS shape, joined)", "m"),
    ("formation_error_final_m", "formation error (final)", "m"),
    ("tracking_error_rms_m", "tracking error (RMS)", "m"),
    ("time_to_goal_s", "time to goal", "s"),
    ("control_effort", "control effort", "m²/s³"),
    ("solve_ms_median", "solve time median", "ms"),
    ("solve_ms_p95", "solve time p95", "ms"),
    ("solve_ms_p99", "solve time p99", "ms"),
    ("solve_ms_max", "solve time max", "ms"),
    ("agent_solve_ms_max_median", "slowest vehicle solve median", "ms"),
    ("solver_failures", "solver failures", "ticks"),
    ("fallbacks_shifted", "fallback: shifted plan", "ticks"),
    ("fallbacks_braking", "fallback: braking", "ticks"),
    ("ticks", "ticks", ""),
)


def _format(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:.3f}"
    return str(value)


def metrics_table(metrics: dict[str, Any]) -> str:
    """The metrics as an aligned two-column table with units."""
    # Rows of the distributed controller only appear when its metrics are there.
    rows = [r for r in _ROWS if r[0] != "agent_solve_ms_max_median" or r[0] in metrics]
    labels = [label for _, label, _ in rows]
    width = max(map(len, labels))
    values = [_format(metrics.get(key)) for key, _, _ in rows]
    value_width = max(map(len, values))
    return "\n".join(
        f"{label:<{width}}  {value:>{value_width}} {unit}".rstrip()
        for (_, label, unit), value in zip(rows, values, strict=True)
    )


def _json_safe(value: Any) -> Any:
    """JSON without NaN/Infinity (not valid JSON): non-finite floats become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _config_dict(scenario: Any) -> dict[str, Any]:
    import dataclasses

    return {
        "mpc": dataclasses.asdict(scenario.mpc),
        "plant": dataclasses.asdict(scenario.plant),
        "duration_s": scenario.duration_s,
        "goal_tolerance_m": scenario.goal_tolerance_m,
        "seed": scenario.seed,
        "n_drones": scenario.n_drones,
        "n_obstacles": len(scenario.obstacles),
    }


def run_simulate(args: argparse.Namespace) -> int:
    from service.mpc import AVOIDANCE_METHODS, ConfigError
    from service.scenario import ScenarioError, load_scenario, scenario_names
    from service.simulation import make_controller, simulate

    if args.avoidance is not None and args.avoidance not in AVOIDANCE_METHODS:
        raise UsageError(
            f"unknown avoidance method {args.avoidance!r} (known: {', '.join(AVOIDANCE_METHODS)})"
        )
    try:
        scenario = load_scenario(
            args.scenario,
            avoidance=args.avoidance,
            formation=args.formation,
            horizon=args.horizon,
            control_horizon=args.control_horizon,
            time_budget_s=None if args.time_budget is None else args.time_budget / 1e3,
            nlp_hessian=args.nlp_hessian,
        )
    except ScenarioError as err:
        if err.key == "name":
            known = ", ".join(scenario_names())
            raise UsageError(f"unknown scenario {args.scenario!r} (known: {known})") from None
        raise UsageError(str(err)) from None
    if not args.quiet:
        print(
            f"simulating {scenario.name}: {scenario.n_drones} drones, {len(scenario.obstacles)} "
            f"obstacles, {scenario.mpc.avoidance} avoidance, {scenario.mpc.formation} formation, "
            f"K = {scenario.mpc.horizon}, C = {scenario.mpc.control_horizon}, "
            f"{scenario.duration_s:g} s, {args.controller} controller",
            file=sys.stderr,
        )
    try:
        controller = make_controller(scenario, args.controller, engine=args.engine,
                                     workers=args.workers, ray_address=args.ray_address)
    except ConfigError as err:
        raise UsageError(f"--controller {args.controller}: {err}") from None
    started = time.monotonic()
    meter = TerminalProgress(scenario.name, scenario.mpc.dt) if (
        not args.quiet and sys.stderr.isatty()) else None
    try:
        result = simulate(scenario, controller=controller, progress=meter)
    finally:
        if meter is not None:
            meter.clear()
        close = getattr(controller, "close", None)
        if close is not None:  # a distributed engine's worker processes
            close()
    if not args.quiet:
        m = result.metrics
        print(f"{scenario.name}: {m.get('ticks')} ticks in {time.monotonic() - started:.1f} s "
              f"wall, {'completed' if m.get('completed') else 'NOT completed'}, "
              f"{m.get('collisions')} collisions", file=sys.stderr)
        print(metrics_table(result.metrics))
    if args.json is not None:
        payload = {
            "scenario": scenario.name,
            "description": scenario.description,
            "method": scenario.mpc.avoidance,
            "formation": scenario.mpc.formation,
            "controller": args.controller,
            "engine": args.engine if args.controller == "distributed" else None,
            "config": _config_dict(scenario),
            "metrics": result.metrics,
            **result.metrics,
        }
        Path(args.json).write_text(json.dumps(_json_safe(payload), indent=2), encoding="utf-8")
    if args.plot is not None:
        from service.plotting import save_plot

        save_plot(result, args.plot, r_drone=scenario.mpc.avoidance_params.r_drone)
    ok = bool(result.metrics["completed"]) and result.metrics["collisions"] == 0
    return EXIT_OK if ok else EXIT_FAILED


class TerminalProgress:
    """One updating line on a terminal while ``simulate`` runs: simulated time, ticks, the
    wall time per tick (mostly the solve) and an estimate of what is left."""

    MIN_INTERVAL_S = 0.2

    def __init__(self, name: str, dt: float, stream: Any = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.name, self.dt = name, dt
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.start = self._last_draw = clock()
        self._last_tick, self._last_tick_wall = 0, self.start
        self._ms_per_tick: float | None = None
        self._width = 0

    def __call__(self, done: int, total: int) -> None:
        now = self.clock()
        if now - self._last_draw < self.MIN_INTERVAL_S and done < total:
            return
        if done > self._last_tick:
            self._ms_per_tick = (now - self._last_tick_wall) * 1000.0 / (done - self._last_tick)
        self._last_tick, self._last_tick_wall, self._last_draw = done, now, now
        per_tick = (now - self.start) / done if done else 0.0
        left = per_tick * (total - done)
        ms = "-" if self._ms_per_tick is None else f"{self._ms_per_tick:.0f}"
        line = (f"{self.name}: t = {done * self.dt:.1f} / {total * self.dt:.1f} s, "
                f"tick {done}/{total}, {ms} ms/tick, ~{left:.0f} s left")
        pad = max(0, self._width - len(line))
        self._width = len(line)
        self.stream.write("\r" + line + " " * pad)
        self.stream.flush()

    def clear(self) -> None:
        if self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _budget_ms(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected milliseconds or inf, got {text!r}") from None
    if not value > 0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be > 0 ms (inf: no limit), got {text}")
    return value


def add_simulate_parser(subparsers: SubParsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="run a scenario offline in closed loop and report metrics",
        description="Run a shipped scenario (by name) or a scenario TOML file in closed loop.",
    )
    p.add_argument("scenario", help="scenario name (see `formation-gcs scenarios`) or TOML path")
    p.add_argument("--avoidance", metavar="METHOD",
                   help="explicit | penalty-linear | log-barrier | polyhedral")
    p.add_argument("--formation", choices=("virtual", "consensus"))
    p.add_argument("--controller", choices=("centralized", "distributed"), default="centralized",
                   help="one fleet-wide MPC (default) or one QP per vehicle (docs/distributed.md)")
    p.add_argument("--engine", choices=("local", "process", "ray"), default="local",
                   help="distributed only: where the vehicle QPs run (default: in-process)")
    p.add_argument("--workers", type=_positive_int, metavar="W",
                   help="distributed --engine process|ray: worker processes / actors (default 2)")
    p.add_argument("--ray-address", metavar="A", dest="ray_address",
                   help="--engine ray: the Ray cluster to join (default: a local Ray instance)")
    p.add_argument("--horizon", type=_positive_int, metavar="K", help="prediction horizon K")
    p.add_argument("--control-horizon", type=_positive_int, metavar="C", help="control horizon C")
    p.add_argument("--time-budget", type=_budget_ms, metavar="MS",
                   help="wall-clock budget per solve in ms (default 0.6 dt - 10 ms; inf: none)")
    p.add_argument("--nlp-hessian", choices=("method", "exact", "limited-memory"),
                   dest="nlp_hessian",
                   help="IPOPT's Hessian for explicit / log-barrier (default: the method's own, "
                        "limited-memory for log-barrier, exact for explicit)")
    p.add_argument("--json", type=Path, metavar="OUT", help="write metrics and config as JSON")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="write top and side view PNG")
    p.add_argument("--quiet", action="store_true", help="print nothing; use the exit code")
    p.set_defaults(handler=run_simulate)


# --------------------------------------------------------------------------------- scenarios

def run_scenarios(args: argparse.Namespace) -> int:
    from service.scenario import load_scenario, scenario_names

    names = scenario_names()
    width = max(map(len, names), default=0)
    for name in names:
        s = load_scenario(name)
        print(f"{name:<{width}}  {s.n_drones:>2} drones  {s.description}")
    return EXIT_OK


def add_scenarios_parser(subparsers: SubParsers) -> None:
    p = subparsers.add_parser("scenarios", help="list the shipped scenarios")
    p.set_defaults(handler=run_scenarios)


# ------------------------------------------------------------------------------------- main

def add_service_parsers(subparsers: SubParsers) -> None:
    """``serve`` and ``replay`` (service.serve_cli), imported only when the parser is built."""
    from service.serve_cli import add_replay_parser, add_serve_parser

    add_serve_parser(subparsers)
    add_replay_parser(subparsers)


#: Sub-command adders, in help order.
COMMANDS: list[Callable[[SubParsers], None]] = [
    add_simulate_parser,
    add_scenarios_parser,
    add_service_parsers,
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # one line, exit code 2, no traceback
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    from service import __version__

    parser = _Parser(prog="formation-gcs", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"formation-gcs {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    subparsers.required = True
    for add in COMMANDS:
        add(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        handler = getattr(args, "handler", None) or args.func
        return int(handler(args))
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
