"""mavlink_bridge.tasks: owned tasks are reported when they fail, restarted when supervised,
and all cancelled and awaited by close(), even when a cancel is swallowed on the way."""

import asyncio

import pytest

from mavlink_bridge.tasks import TaskSupervisor, cancel_and_wait


async def test_a_failed_task_is_reported_and_forgotten() -> None:
    failures: list[tuple[str, str]] = []
    tasks = TaskSupervisor("test", on_failure=lambda t, exc: failures.append((t.get_name(),
                                                                              str(exc))))

    async def boom() -> None:
        raise ValueError("bad packet")

    task = tasks.spawn(boom(), "boom")
    await asyncio.wait({task})
    await asyncio.sleep(0)          # the done callback runs after the task ends
    assert failures == [("boom", "bad packet")]
    assert len(tasks) == 0


async def test_close_cancels_and_awaits_every_task() -> None:
    tasks = TaskSupervisor("test")
    finished: list[str] = []

    async def forever(name: str) -> None:
        try:
            await asyncio.Event().wait()
        finally:
            finished.append(name)

    for name in ("a", "b", "c"):
        tasks.spawn(forever(name), name)
    await asyncio.sleep(0)
    assert sorted(t.get_name() for t in tasks) == ["a", "b", "c"]
    await tasks.close()
    assert sorted(finished) == ["a", "b", "c"] and len(tasks) == 0


async def test_a_supervised_task_is_started_again_until_cancelled() -> None:
    tasks = TaskSupervisor("test")
    runs: list[int] = []
    ends: list[str] = []
    third = asyncio.Event()

    async def run() -> None:
        runs.append(len(runs))
        if len(runs) == 1:
            raise RuntimeError("scheduling bug")
        if len(runs) == 3:
            third.set()
            await asyncio.Event().wait()

    tasks.supervise(run, "loop", restart_s=0.0, on_end=ends.append)
    await asyncio.wait_for(third.wait(), 5)
    assert ends == ["failed: RuntimeError('scheduling bug')", "returned"]
    await tasks.close()
    assert len(tasks) == 0 and len(runs) == 3


async def test_a_task_whose_cancel_lands_with_a_result_still_ends():
    """The control tick's shape (service.control.solver.SolveWorker.solve): a bounded wait on a
    future whose result lands as the cancel does. With asyncio.timeout the cancel is kept; with
    Python 3.11's wait_for it was dropped on every such collision, and on a loaded machine
    cancel_and_wait's re-cancels missed for more than 10 s (the test failed, and its teardown
    then spun for ever on the same task)."""
    loop = asyncio.get_running_loop()
    ticks = 0
    stop = False

    async def ticking():
        nonlocal ticks
        while not stop:
            fut = loop.create_future()
            loop.call_soon(fut.set_result, None)        # the solve lands ...
            async with asyncio.timeout(1.0):
                await asyncio.shield(fut)
            ticks += 1

    task = asyncio.create_task(ticking())
    try:
        await asyncio.sleep(0.05)
        await asyncio.wait_for(cancel_and_wait([task]), 10.0)
        assert task.done() and task.cancelled() and ticks > 0
    finally:
        stop = True  # however the above ended, the task ends (no teardown spinning on it)
        await asyncio.wait([task], timeout=5.0)


async def test_none_entries_and_failed_tasks_are_fine():
    async def fails():
        raise RuntimeError("boom")

    failed = asyncio.create_task(fails())
    await asyncio.sleep(0)
    sleeper = asyncio.create_task(asyncio.sleep(3600))
    await cancel_and_wait([None, failed, sleeper])
    assert failed.done() and sleeper.cancelled()


async def _cancel_as_it_is_woken(waiting: asyncio.Task, wake) -> None:
    """``wake()`` (the result lands) and ``waiting.cancel()`` in one loop iteration: the
    collision Python 3.11's wait_for resolves by returning the result and dropping the cancel."""
    for _ in range(5):
        await asyncio.sleep(0)          # the task is parked on its wait
    wake()
    waiting.cancel()
    await asyncio.wait([waiting], timeout=5.0)


async def test_asyncio_timeout_keeps_a_cancel_that_lands_with_the_result():
    """The shape the bridge uses instead of wait_for (Python >= 3.11, pyproject's minimum)."""
    event = asyncio.Event()

    async def waits() -> None:
        async with asyncio.timeout(60):
            await event.wait()

    task = asyncio.create_task(waits())
    await _cancel_as_it_is_woken(task, event.set)
    assert task.cancelled()


async def test_the_replay_player_wait_ends_on_a_cancel_that_lands_with_a_change():
    """mavlink_bridge/replay.py: a seek/pause (the change event set) just before close()."""
    from mavlink_bridge.replay import ReplayTransport
    from mavlink_bridge.url import parse_link_url

    player = ReplayTransport(parse_link_url("replay:///tmp/none.tlog"))
    for wait_s in (None, 60.0):
        task = asyncio.create_task(player._wait_change(wait_s))
        await _cancel_as_it_is_woken(task, player._changed.set)
        assert task.cancelled(), wait_s


async def test_a_task_transport_closes_even_when_its_task_swallows_one_cancel():
    from mavlink_bridge.replay import ReplayTransport
    from mavlink_bridge.url import parse_link_url

    swallowed = []

    async def stubborn() -> None:
        try:
            await asyncio.Event().wait()
        except asyncio.CancelledError:
            swallowed.append(1)     # as wait_for did on 3.11: carry on
        await asyncio.Event().wait()

    transport = ReplayTransport(parse_link_url("replay:///tmp/none.tlog"))
    transport._task = asyncio.create_task(stubborn())
    await asyncio.sleep(0)
    await asyncio.wait_for(transport.close(), 10.0)
    assert swallowed == [1] and transport._task is None and not transport.connected


async def test_a_task_transport_close_reports_that_its_task_had_failed():
    from mavlink_bridge.replay import ReplayTransport
    from mavlink_bridge.url import parse_link_url

    async def fails() -> None:
        raise OSError("serial port unplugged")

    transport = ReplayTransport(parse_link_url("replay:///tmp/none.tlog"))
    transport._task = asyncio.create_task(fails())
    await asyncio.sleep(0)
    with pytest.raises(OSError, match="unplugged"):
        await transport.close()
