"""service.console: service events as log lines, and the periodic status line."""

import asyncio
import logging
from types import SimpleNamespace

import pytest

from service.config import ServiceConfig
from service.console import EVENT_LOGGER, STATUS_LOGGER, log_event, report_status, status_line
from service.control.metrics import LoopMetrics
from service.mission.machine import MissionState
from service.runtime import Runtime


class FakeMission:
    def __init__(self, state: MissionState, progress: float) -> None:
        self.state, self._progress = state, progress

    def progress(self) -> float:
        return self._progress


def fake_runtime(ticks: int = 0) -> SimpleNamespace:
    metrics = LoopMetrics(tick_hz=10.0, deadline_ms=80.0, ticks=ticks, formation_error_m=0.123)
    for ms in range(1, 101):
        metrics.solve_ms.add(float(ms))
    snapshot = {1: SimpleNamespace(lost=False), 2: SimpleNamespace(lost=True),
                3: SimpleNamespace(lost=False)}
    return SimpleNamespace(
        mission=FakeMission(MissionState.FLYING, 0.42), loop=SimpleNamespace(metrics=metrics),
        bridge=SimpleNamespace(snapshot=lambda: snapshot),
        config=SimpleNamespace(time_scale=2.0))


def test_status_line_names_mission_vehicles_rate_solve_and_formation_error() -> None:
    line = status_line(fake_runtime(), 9.96)
    assert line == ("mission flying 42%, vehicles 2 ok 1 lost, tick 10.0 Hz, "
                    "solve p95 95.0 ms, formation error 0.12 m")


def test_status_line_before_the_service_runs() -> None:
    idle = SimpleNamespace(mission=None, loop=None, bridge=None)
    assert status_line(idle, None) == ("mission idle, vehicles 0 ok 0 lost, tick -, "
                                       "solve p95 -, formation error -")


async def test_report_status_measures_ticks_per_simulated_second(caplog) -> None:
    runtime = fake_runtime(ticks=0)
    wall = [100.0]
    two_lines = asyncio.Event()
    calls = 0

    async def sleep(seconds: float) -> None:
        nonlocal calls
        calls += 1
        if calls == 3:  # two intervals done and logged
            two_lines.set()
            await asyncio.Event().wait()
        wall[0] += seconds
        runtime.loop.metrics.ticks += 50  # 50 ticks in 10 wall s at time scale 2: 2.5 Hz sim

    caplog.set_level(logging.INFO, logger=STATUS_LOGGER)
    task = asyncio.create_task(report_status(runtime, 10.0, clock=lambda: wall[0], sleep=sleep))
    await asyncio.wait_for(two_lines.wait(), 5.0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert len(caplog.records) == 2
    assert all("tick 2.5 Hz" in r.getMessage() for r in caplog.records)
    assert caplog.records[0].name == STATUS_LOGGER


def test_events_are_logged_at_their_level_except_link_loss(caplog) -> None:
    caplog.set_level(logging.DEBUG, logger=EVENT_LOGGER)
    log_event("fallback", "brake: solve missed its deadline", "warning")
    log_event("mission", "flying -> holding: goal reached", "info")
    log_event("link_lost", "vehicle 3: link lost", "warning")  # the bridge logs that one
    got = [(r.levelno, r.getMessage()) for r in caplog.records]
    assert got == [(logging.WARNING, "brake: solve missed its deadline"),
                   (logging.INFO, "flying -> holding: goal reached")]


def test_runtime_events_reach_the_console_throttled_like_the_dashboard(caplog) -> None:
    caplog.set_level(logging.INFO, logger=EVENT_LOGGER)
    runtime = Runtime(ServiceConfig(record=False))
    runtime.emit("mission", "idle -> preparing: start requested", "info")
    for _ in range(20):
        runtime.emit("fallback", "shifted: solve missed its deadline", "warning")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["idle -> preparing: start requested", "shifted: solve missed its deadline"]
