"""The formation-gcs console script: simulate (JSON, plot, exit codes) and scenarios."""

import json
import socket
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
from ports import free_port

from service.cli import COMMANDS, build_parser, main
from service.simulation import METRIC_KEYS
from sim_sitl_stub import free_udp_base_port

SHIPPED_CASE2 = (resources.files("service") / "scenarios" / "case2.toml").read_text("utf-8")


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
          "--control-horizon", "6", "--time-budget", "40", "--json", str(out), "--quiet"])
    assert capsys.readouterr().out == ""
    cfg = json.loads(out.read_text())["config"]["mpc"]
    assert (cfg["formation"], cfg["horizon"], cfg["control_horizon"]) == ("virtual", 12, 6)
    assert cfg["time_budget_s"] == 0.04


@pytest.mark.parametrize(
    ("argv", "needle", "known"),
    [
        (["simulate", "case9"], "case9", "case1"),
        (["simulate", "case2", "--avoidance", "teleport"], "teleport", "polyhedral"),
        (["simulate", "case2", "--formation", "blob"], "blob", "consensus"),
        (["simulate", "case2", "--horizon", "0"], "--horizon", ">= 1"),
        (["simulate", "case2", "--horizon", "5", "--control-horizon", "9"], "control_horizon", ""),
        (["simulate", "case2", "--time-budget", "0"], "--time-budget", "> 0 ms"),
        (["simulate", "case2", "--time-budget", "soon"], "--time-budget", "milliseconds"),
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


# ---------------------------------------------------- serve: wrong usage, as a user runs it

def _run_all(cases: list[list[str]], cwd: Path) -> list[subprocess.CompletedProcess[str]]:
    """Run ``python -m service.cli ARGS`` for every case at once (each is a fresh interpreter)."""
    procs = [
        subprocess.Popen([sys.executable, "-m", "service.cli", *argv], cwd=cwd, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for argv in cases
    ]
    out = []
    for argv, proc in zip(cases, procs, strict=True):
        stdout, stderr = proc.communicate(timeout=120)
        out.append(subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr))
    return out


def test_each_wrong_serve_usage_exits_2_with_one_line_and_no_traceback(tmp_path: Path) -> None:
    typo = tmp_path / "typo.toml"
    typo.write_text(SHIPPED_CASE2.replace("horizon = 20", "horizn = 20"), encoding="utf-8")
    broken = tmp_path / "broken.toml"
    broken.write_text(SHIPPED_CASE2.replace("horizon = 20", "horizon = "), encoding="utf-8")
    line = SHIPPED_CASE2.splitlines().index("horizon = 20") + 1
    port = _free_tcp_port()
    base = ["serve", "--port", str(port), "--record-dir", str(tmp_path / "rec"),
            "--stub-base-port", str(free_udp_base_port(2))]
    cases = {
        "unknown scenario 'nosuch' (known: case1": [*base, "--stub", "1", "--scenario", "nosuch"],
        "unknown key 'horizn' in [mpc] (did you mean 'horizon'?)":
            [*base, "--stub", "1", "--scenario", str(typo)],
        f"broken.toml, line {line}, column ": [*base, "--stub", "1", "--scenario", str(broken)],
        "unknown avoidance method 'nosuch' (known: explicit":
            [*base, "--stub", "1", "--avoidance", "nosuch"],
        "unknown scheme 'foo'": [*base, "--connect", "foo://bar"],
        "invalid choice: 'blob'": [*base, "--stub", "1", "--formation", "blob"],
    }
    for (needle, argv), proc in zip(cases.items(), _run_all(list(cases.values()), tmp_path),
                                    strict=True):
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (argv, proc.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: formation-gcs serve: "), proc.stderr
        assert needle in lines[0], (needle, lines[0])
        assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert not (tmp_path / "rec").exists()  # nothing started, nothing recorded


def test_serve_on_a_port_in_use_says_so_before_announcing_anything(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        [proc] = _run_all([["serve", "--stub", "1", "--port", str(port), "--record-dir",
                            str(tmp_path / "rec"), "--stub-base-port",
                            str(free_udp_base_port(1))]], tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (f"error: formation-gcs serve: cannot listen on 127.0.0.1:"
                                   f"{port}: address already in use (choose another --port)")
    assert "API and dashboard" not in proc.stdout and proc.stdout == ""
    assert not (tmp_path / "rec").exists()


def test_version(capsys) -> None:
    import mavlink_bridge
    import service
    import sim_sitl_stub

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"formation-gcs {service.__version__}"
    assert service.__version__ == mavlink_bridge.__version__ == sim_sitl_stub.__version__
    assert service.__version__[0].isdigit()


def _free_tcp_port() -> int:
    return free_port()


def test_terminal_progress_updates_one_line_and_clears_it() -> None:
    import io

    from service.cli import TerminalProgress

    out, wall = io.StringIO(), [0.0]
    meter = TerminalProgress("forest", 0.1, stream=out, clock=lambda: wall[0])
    for k in range(1, 101):
        wall[0] += 0.05  # 50 ms per tick
        meter(k, 100)
    text = out.getvalue()
    frames = [f for f in text.split("\r") if f]
    assert "\n" not in text and len(frames) < 30  # redrawn in place, at most 5 times a second
    assert frames[-1].startswith("forest: t = 10.0 / 10.0 s, tick 100/100, 50 ms/tick")
    meter.clear()
    assert out.getvalue().endswith("\r") and out.getvalue()[len(text):].strip() == ""


def test_simulate_off_a_terminal_prints_no_progress_and_a_summary(capsys) -> None:
    assert main(["simulate", "case1", "--horizon", "8", "--control-horizon", "4"]) in (0, 1)
    err = capsys.readouterr().err
    assert "\r" not in err
    assert "case1: 360 ticks in " in err and "collisions" in err


def test_serve_with_a_vehicle_port_in_use_is_one_line(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        [proc] = _run_all([["serve", "--connect", f"udpin://127.0.0.1:{port}", "--port",
                            str(_free_tcp_port()), "--record-dir", str(tmp_path / "rec")]],
                          tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot listen on 127.0.0.1:{port}" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("content, why", [(b"", "empty"), (b"hello\n" * 50, "not a .tlog")])
def test_replay_of_a_file_that_is_no_tlog_exits_2(tmp_path, capsys, content, why) -> None:
    path = tmp_path / "x.tlog"
    path.write_bytes(content)
    assert main(["replay", str(path), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert why in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_sigterm_stops_serve_and_its_stub_vehicles(tmp_path) -> None:
    """SIGTERM is handled like Ctrl-C: the stub subprocess does not outlive the service."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    from sim_sitl_stub import free_udp_base_port

    base = free_udp_base_port(1)
    http_port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--stub", "1", "--port", str(http_port),
         "--stub-base-port", str(base), "--record-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            if "API and dashboard" in line or time.monotonic() > deadline:
                break
        time.sleep(1.0)                         # the stub subprocess is up and sending
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", base))             # where the stub vehicle sends
        s.settimeout(2.0)
        with pytest.raises(TimeoutError):
            s.recvfrom(4096)                    # nothing: the stub process is gone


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
