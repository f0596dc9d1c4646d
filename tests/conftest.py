"""Shared pytest configuration and the closed-loop flight checks several test files share."""

import asyncio
import contextlib
import faulthandler
import os
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import pytest

# pymavlink picks its protocol version at import time: force MAVLink 2 before anything imports it.
os.environ.setdefault("MAVLINK20", "1")


# Every port a test picks comes from tests/ports.py (this worker's block, below the ephemeral
# range), the stub's free_udp_base_port included: probing port 0 raced across xdist workers.
import ports
from ports import free_port

from sim_sitl_stub import fleet as _stub_fleet

_stub_fleet.use_port_source(ports.free_udp_base_port)


def free_udp_port() -> int:
    """A loopback port (UDP and TCP free) that no other test of this run is handed."""
    return free_port()


async def until(pred, timeout_s: float = 3.0, what: str = "condition",
                period: float = 0.02) -> None:
    """Poll ``pred()`` every ``period`` s until it holds; an AssertionError naming ``what`` when it
    has not within ``timeout_s`` (wall clock)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(period)


@pytest.fixture
def idle_link() -> str:
    """A ``udpin://`` link on a free loopback port, for a service no vehicle talks to."""
    return f"udpin://127.0.0.1:{free_udp_port()}"


def pytest_collection_modifyitems(config, items):
    """End-to-end flights (real sockets, stub vehicles, the service at a time scale) get one
    rerun: on a loaded 2-core machine a starved process can push a flight-quality bound (RMS,
    separation margin) over its line. A rerun shows as R in the output and is counted; a
    behaviour that fails twice still fails. The known flakes are listed in the open issues."""
    grouped = config.pluginmanager.hasplugin("xdist")
    for item in items:
        if item.get_closest_marker("e2e") is not None:
            if item.get_closest_marker("flaky") is None:
                item.add_marker(pytest.mark.flaky(reruns=1))
            # pytest-xdist (`pytest -n 2 --dist loadgroup`): every flight on one worker, one
            # at a time as in a serial run, while the other worker takes the rest of the suite.
            if grouped:
                item.add_marker(pytest.mark.xdist_group("e2e"))
        elif grouped and item.get_closest_marker("flight") is not None:
            # A browser test flying a real service: beside an e2e flight on a loaded 2-core
            # machine both starved (takeoffs timed out); with them it waits its turn. Its
            # module's tests stay together and in order (collection order within a group).
            item.add_marker(pytest.mark.xdist_group("e2e"))
        elif grouped:
            # The rest by module, in file order: modules share a served app, a browser page or
            # a built solver in module fixtures, and some tests build on the one before (the
            # token entered, the fleet armed); split over two workers they saw other states.
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))


#: A test still running this long before its timeout prints where every thread and asyncio task
#: waits, so a hang on a loaded machine leaves a trace of its cause in the report.
HANG_REPORT_LEAD_S = 20.0


def _running_loops() -> list[asyncio.AbstractEventLoop]:
    """The event loops running in any thread, found on the threads' stacks (gc.get_objects
    misses them once the solver worker has gc.freeze()d what was alive)."""
    loops: dict[int, asyncio.AbstractEventLoop] = {}
    for frame in sys._current_frames().values():
        while frame is not None:
            obj = frame.f_locals.get("self")
            if isinstance(obj, asyncio.AbstractEventLoop) and obj.is_running():
                loops[id(obj)] = obj
            frame = frame.f_back
    return list(loops.values())


def _await_chain(coro: object) -> list[str]:
    """Where a suspended coroutine waits, down the chain of awaits (a task's own stack shows
    only its outermost frame)."""
    lines = []
    while coro is not None:
        frame = getattr(coro, "cr_frame", None) or getattr(coro, "gi_frame", None)
        if frame is None:
            lines.append(f"awaiting {coro!r}"[:300])
            break
        lines.append(f"{frame.f_code.co_filename}:{frame.f_lineno} in {frame.f_code.co_name}")
        coro = getattr(coro, "cr_await", None) or getattr(coro, "gi_yieldfrom", None)
    return lines


def _dump_hang(nodeid: str) -> None:
    """Thread stacks and asyncio task stacks, to stderr (shown with the failure) and to a file
    in HANG_REPORT_DIR (default: the temp dir), which a rerun that passes does not hide."""
    folder = Path(os.environ.get("HANG_REPORT_DIR") or tempfile.gettempdir())
    name = "hang-" + "".join(c if c.isalnum() else "_" for c in nodeid)[-120:] + ".txt"
    with contextlib.suppress(OSError), open(folder / name, "w") as f:
        for out in (f, sys.__stderr__):
            print(f"\n=== {nodeid}: close to its timeout; threads and asyncio tasks ===",
                  file=out)
            faulthandler.dump_traceback(file=out, all_threads=True)
            try:      # read from another thread while the loop runs: best effort
                loops = _running_loops()
                for loop in loops:
                    for task in list(asyncio.all_tasks(loop)):
                        print(f"--- {task.get_name()}", file=out)
                        for line in _await_chain(task.get_coro()):
                            print(f"    {line}", file=out)
            except Exception:
                traceback.print_exc(file=out)
            out.flush()


@pytest.fixture(autouse=True)
def _hang_report(request):
    marker = request.node.get_closest_marker("timeout")
    timeout = marker.args[0] if marker is not None and marker.args else None
    if not timeout or timeout <= 2 * HANG_REPORT_LEAD_S:
        yield
        return
    timer = threading.Timer(timeout - HANG_REPORT_LEAD_S, _dump_hang, (request.node.nodeid,))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


#: What failed in each attempt that was rerun, for the terminal summary.
_RERUN_FAILURES: list[tuple[str, str]] = []


def pytest_runtest_logreport(report):
    """What failed in an attempt that was rerun goes to the terminal summary (the progress
    line shows only its R, and a rerun that passes hid it) and, with HANG_REPORT_DIR set, to a
    file there with the captured output: a flake's cause is in this report."""
    if report.outcome != "rerun":
        return
    _RERUN_FAILURES.append((report.nodeid, report.longreprtext))
    folder = os.environ.get("HANG_REPORT_DIR")
    if folder:
        name = "rerun-" + "".join(c if c.isalnum() else "_" for c in report.nodeid)[-120:]
        with contextlib.suppress(OSError), open(Path(folder) / f"{name}.txt", "a") as f:
            print(f"=== {report.nodeid} ({report.when}, {report.duration:.1f} s)", file=f)
            print(report.longreprtext, file=f)
            for title, text in report.sections:
                print(f"--- {title}\n{text[-20000:]}", file=f)


def pytest_terminal_summary(terminalreporter):
    for nodeid, text in _RERUN_FAILURES:
        terminalreporter.write_sep("-", f"first failure of rerun test {nodeid}")
        terminalreporter.write_line(text[-4000:])


#: Closed-loop formation bounds of the paper cases (final / RMS shape error, m), shared by every
#: controller flown on them.
FINAL_ERROR_M = 0.5
RMS_ERROR_M = 1.0


def assert_completed_without_collision(scenario, metrics: dict) -> None:
    """Every drone reached its goal within the scenario's duration, with no collision event."""
    assert metrics["collisions"] == 0, metrics
    assert metrics["completed"], metrics
    assert metrics["time_to_goal_s"] is not None
    assert metrics["time_to_goal_s"] <= scenario.duration_s, metrics


def assert_clear_in_continuous_time(scenario, metrics: dict) -> None:
    """Clearance >= 0 and separation >= 2 R_drone, between the samples too."""
    r_drone = scenario.mpc.avoidance_params.r_drone
    assert metrics["min_clearance_m"] >= 0.0, metrics
    assert metrics["min_separation_m"] >= 2 * r_drone, metrics


def assert_formation_kept(metrics: dict) -> None:
    """Final and RMS formation error within FINAL_ERROR_M / RMS_ERROR_M."""
    assert metrics["formation_error_final_m"] < FINAL_ERROR_M, metrics
    assert metrics["formation_error_rms_m"] < RMS_ERROR_M, metrics
