"""``python -m sim_sitl_stub`` as a subprocess: vehicles heartbeat to P and P+1, SIGTERM exits 0."""

import os
import signal
import subprocess
import sys
import time

import pytest

from sim_sitl_stub import free_udp_base_port
from sim_sitl_stub.__main__ import autopilot_list, build_parser
from sim_sitl_stub.testing import GcsLink

pytestmark = pytest.mark.timeout(60)


def start_cli(*args: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "sim_sitl_stub", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def read_lines(proc: subprocess.Popen[str], n: int) -> list[str]:
    assert proc.stdout is not None
    return [proc.stdout.readline().strip() for _ in range(n)]


async def test_two_vehicles_heartbeat_to_consecutive_ports_and_sigterm_exits_0() -> None:
    base = free_udp_base_port(2)
    links = [GcsLink(base), GcsLink(base + 1)]
    proc = start_cli(
        "--count", "2", "--base-port", str(base), "--autopilot", "mixed", "--time-scale", "2"
    )
    try:
        lines = read_lines(proc, 2)
        assert lines[0].startswith(f"sysid=1 autopilot=px4 port={base}")
        assert lines[1].startswith(f"sysid=2 autopilot=ardupilot port={base + 1}")
        hb0 = await links[0].recv("HEARTBEAT", timeout_s=5.0)
        hb1 = await links[1].recv("HEARTBEAT", timeout_s=5.0)
        assert (hb0.get_srcSystem(), hb0.autopilot) == (1, 12)
        assert (hb1.get_srcSystem(), hb1.autopilot) == (2, 3)
        # The vehicle answers whoever talks to it.
        ack = await links[1].command(2, 400, 0)  # disarm while disarmed: accepted
        assert ack.result == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for link in links:
            link.close()
        if proc.stdout:
            proc.stdout.close()
        if proc.stderr:
            proc.stderr.close()


def test_sigint_also_exits_cleanly_and_gcs_port_sends_all_to_one_port() -> None:
    port = free_udp_base_port(1)
    link = GcsLink(port)
    proc = start_cli("--count", "3", "--gcs-port", str(port))
    try:
        lines = read_lines(proc, 3)
        assert all(f"port={port}" in line for line in lines)
        seen: set[int] = set()
        deadline = time.monotonic() + 5.0
        while seen != {1, 2, 3} and time.monotonic() < deadline:
            seen |= {m.get_srcSystem() for m in link.poll() if m.get_type() == "HEARTBEAT"}
            time.sleep(0.01)
        assert seen == {1, 2, 3}
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        link.close()
        for stream in (proc.stdout, proc.stderr):
            if stream:
                stream.close()


def test_bad_options_exit_with_a_message() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sim_sitl_stub", "--count", "1", "--time-scale", "-1"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "time_scale" in proc.stderr
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--home", "1,2"])


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--count", "0"], "--count: must be in 1..254, got 0"),
        (["--count", "two"], "--count: expected an integer"),
        (["--home", "1,2"], "--home"),
        (["--autopilot", "betaflight"], "betaflight"),
        (["--bogus"], "--bogus"),
        (["--base-port", "65530", "--count", "10"], "base_port"),
    ],
)
def test_each_wrong_usage_exits_2_with_one_line_and_no_traceback(
    argv: list[str], needle: str
) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sim_sitl_stub", *argv], capture_output=True, text=True, timeout=30
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_version_prints_the_package_version() -> None:
    import sim_sitl_stub

    proc = subprocess.run(
        [sys.executable, "-m", "sim_sitl_stub", "--version"],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"sim_sitl_stub {sim_sitl_stub.__version__}"
    assert sim_sitl_stub.__version__[0].isdigit()


def test_parser_and_mixed_autopilots() -> None:
    args = build_parser().parse_args(["--count", "3", "--home", "47.1,8.2,400", "--wind", "1,0,0"])
    assert args.home == (47.1, 8.2, 400.0) and args.wind == (1.0, 0.0, 0.0)
    assert autopilot_list("mixed", 3) == ["px4", "ardupilot", "px4"]
    assert autopilot_list("ardupilot", 2) == ["ardupilot", "ardupilot"]
    assert args.signing_key is None
    key = bytes(range(32))
    assert build_parser().parse_args(["--signing-key", key.hex()]).signing_key == key
    for bad in ("zz", "00" * 31):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["--signing-key", bad])


def test_response_options_parse_and_bad_specs_name_the_key(
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = build_parser().parse_args(["--response", "gain=1.1,drag=0.8,dead_time=0.12,jerk=6"])
    assert args.response.horizontal.gain == 1.1 and args.response.vertical.jerk_max == 6.0
    assert not args.ideal and build_parser().parse_args(["--ideal"]).ideal
    assert build_parser().parse_args([]).response is None  # each personality's own
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--response", "drag=fast"])
    assert "drag='fast'" in capsys.readouterr().err
