"""The formation-gcs console script: simulate (JSON, plot, exit codes) and scenarios."""

import json

import pytest

from service.cli import COMMANDS, build_parser, main
from service.simulation import METRIC_KEYS


def test_simulate_writes_json_and_plot(tmp_path, capsys) -> None:
    out_json, out_png = tmp_path / "out.json", tmp_path / "out.png"
    code = main(["simulate", "case2", "--json", str(out_json), "--plot", str(out_png)])
    printed = capsys.readouterr().out
    data = json.loads(out_json.read_text())
    for key in (*METRIC_KEYS, "scenario", "method", "formation", "config"):
        assert key in data, key
    assert data["scenario"] == "case2" and data["method"] == "polyhedral"
    assert data["formation"] == "virtual" and data["config"]["mpc"]["horizon"] == 20
    assert code == (0 if data["completed"] and data["collisions"] == 0 else 1)
    assert code == 0
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "min clearance" in printed and " m" in printed and "ms" in printed


def test_simulate_overrides_reach_the_config(tmp_path, capsys) -> None:
    out = tmp_path / "o.json"
    main(["simulate", "case1", "--formation", "virtual", "--horizon", "12",
          "--control-horizon", "6", "--json", str(out), "--quiet"])
    assert capsys.readouterr().out == ""
    cfg = json.loads(out.read_text())["config"]["mpc"]
    assert (cfg["formation"], cfg["horizon"], cfg["control_horizon"]) == ("virtual", 12, 6)


@pytest.mark.parametrize(
    ("argv", "needle", "known"),
    [
        (["simulate", "case9"], "case9", "case1"),
        (["simulate", "case2", "--avoidance", "teleport"], "teleport", "polyhedral"),
        (["simulate", "case2", "--formation", "blob"], "blob", "consensus"),
        (["simulate", "case2", "--horizon", "0"], "--horizon", ">= 1"),
        (["simulate", "case2", "--horizon", "5", "--control-horizon", "9"], "control_horizon", ""),
        (["launch"], "launch", "simulate"),
        ([], "required", "COMMAND"),
    ],
)
def test_bad_usage_exits_2_with_one_line(argv, needle, known, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error:") and needle in last and known in last
    assert "Traceback" not in err


def test_scenarios_lists_shipped_ones(capsys) -> None:
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("case1", "case2", "forest", "crossing", "swap"):
        assert name in out
    assert "Gaussian" in out


def test_sub_commands_are_pluggable() -> None:
    def add_hello(subparsers) -> None:
        p = subparsers.add_parser("hello", help="say hello")
        p.set_defaults(handler=lambda args: 7)

    COMMANDS.append(add_hello)
    try:
        assert main(["hello"]) == 7
        assert "hello" in build_parser().format_help()
    finally:
        COMMANDS.remove(add_hello)


def test_simulate_with_the_distributed_controller(tmp_path, capsys) -> None:
    out = tmp_path / "d.json"
    code = main(["simulate", "case2", "--controller", "distributed", "--json", str(out)])
    data = json.loads(out.read_text())
    for key in METRIC_KEYS:
        assert key in data, key
    assert data["controller"] == "distributed" and code == 0
    assert 0 < data["agent_solve_ms_max_median"] <= data["solve_ms_median"]
    assert "slowest vehicle solve median" in capsys.readouterr().out


def test_simulate_on_the_process_engine_stops_its_workers(tmp_path, capsys) -> None:
    import multiprocessing

    out = tmp_path / "p.json"
    code = main(["simulate", "case2", "--controller", "distributed", "--engine", "process",
                 "--workers", "2", "--json", str(out), "--quiet"])
    data = json.loads(out.read_text())
    assert code == 0 and data["engine"] == "process" and data["collisions"] == 0
    assert multiprocessing.active_children() == []


def test_distributed_controller_refuses_other_avoidance_methods(capsys) -> None:
    code = main(["simulate", "case2", "--controller", "distributed", "--avoidance", "explicit"])
    assert code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error: --controller distributed") and "polyhedral" in last
