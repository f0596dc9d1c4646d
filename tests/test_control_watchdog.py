"""service.control.watchdog: a stalled control loop gets the fleet held and the mission told."""

import asyncio

import pytest

from service.control.watchdog import Watchdog


class FakeLoop:
    def __init__(self) -> None:
        self.last_good_tick_wall: float | None = None
        self.running = True
        self.holds = 0

    def hold_controlled(self) -> list[int]:
        self.holds += 1
        return [1, 2]


def make(error=None):
    clock = {"t": 100.0}
    loop = FakeLoop()
    stalls: list[tuple[str, list[int]]] = []
    recoveries: list[str] = []
    dog = Watchdog(loop, on_stall=lambda why, held: stalls.append((why, held)),
                   on_recover=recoveries.append, last_error=lambda: error,
                   clock=lambda: clock["t"])
    return dog, loop, clock, stalls, recoveries


def advance(dog, clock, seconds, step=0.1):
    for _ in range(round(seconds / step)):
        clock["t"] += step
        dog.check()


def test_ticking_loop_is_left_alone():
    dog, loop, clock, stalls, _ = make()
    for _ in range(30):
        clock["t"] += 0.1
        loop.last_good_tick_wall = clock["t"]
        dog.check()
    assert not dog.stalled and stalls == [] and loop.holds == 0


def test_no_tick_for_over_a_second_holds_and_reports_then_keeps_holding():
    dog, loop, clock, stalls, recoveries = make()
    loop.last_good_tick_wall = clock["t"]
    advance(dog, clock, 0.2)
    assert loop.holds == 0                   # two late ticks: nothing to do yet
    advance(dog, clock, 0.7)
    assert stalls == [] and not dog.stalled
    assert loop.holds == 6                   # ... but past 0.3 s the hold stream keeps OFFBOARD
    advance(dog, clock, 0.3)
    assert dog.stalled and len(stalls) == 1
    why, held = stalls[0]
    assert why.startswith("control loop stalled") and held == [1, 2]
    holds = loop.holds
    advance(dog, clock, 1.0)
    assert loop.holds == holds + 10          # hold setpoints keep streaming while stalled
    assert len(stalls) == 1                  # ... but the stall is reported once
    loop.last_good_tick_wall = clock["t"]
    advance(dog, clock, 0.1)
    assert not dog.stalled and len(recoveries) == 1 and "ticking again" in recoveries[0]
    assert dog.stalls == 1


def test_failing_ticks_are_named_in_the_reason():
    dog, loop, clock, stalls, _ = make(error="ObstacleError: center (inf, 700.0)")
    loop.last_good_tick_wall = clock["t"]
    advance(dog, clock, 1.2)
    assert stalls[0][0].startswith("control loop failing: ObstacleError")


def test_dead_loop_task_is_named_in_the_reason():
    dog, loop, clock, stalls, _ = make()
    loop.running = False
    advance(dog, clock, 1.2)
    assert "task is not running" in stalls[0][0]


def test_a_frozen_event_loop_is_not_blamed_on_the_control_loop():
    dog, loop, clock, stalls, _ = make()
    loop.last_good_tick_wall = clock["t"]
    dog.check()
    clock["t"] += 3.0        # nothing ran for 3 s, the watchdog included
    dog.check()
    assert stalls == []
    advance(dog, clock, 0.2)  # the event loop runs again but the control loop does not tick
    assert len(stalls) == 1


async def test_run_checks_periodically():
    loop = FakeLoop()
    stalls: list = []
    dog = Watchdog(loop, on_stall=lambda why, held: stalls.append(why), on_recover=lambda msg: None,
                   stall_s=0.05, check_s=0.01)
    task = asyncio.ensure_future(dog.run())
    try:
        for _ in range(300):
            if stalls:
                break
            await asyncio.sleep(0.01)
        assert stalls
    finally:
        task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


def test_while_stalled_is_called_at_every_check_of_a_stall():
    loop = FakeLoop()
    clock = {"t": 0.0}
    seen: list[str] = []
    dog = Watchdog(loop, on_stall=lambda why, held: None, on_recover=lambda msg: None,
                   while_stalled=seen.append, clock=lambda: clock["t"])
    loop.last_good_tick_wall = 0.0
    advance(dog, clock, 1.5)
    assert len(seen) == 4 and all(s.startswith("control loop stalled") for s in seen)
