"""mavlink_bridge.tasks: owned tasks are reported when they fail, restarted when supervised,
and all cancelled and awaited by close(), even when a cancel is swallowed on the way."""

import asyncio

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
    """The control tick's shape: wait_for on a future whose result lands as the cancel does
    (Python 3.11's wait_for then returns the result and drops the cancel)."""
    loop = asyncio.get_running_loop()
    ticks = 0

    async def ticking():
        nonlocal ticks
        while True:
            fut = loop.create_future()
            loop.call_soon(fut.set_result, None)        # the solve lands ...
            await asyncio.wait_for(asyncio.shield(fut), 1.0)
            ticks += 1

    task = asyncio.create_task(ticking())
    await asyncio.sleep(0.05)
    await asyncio.wait_for(cancel_and_wait([task]), 10.0)
    assert task.done() and ticks > 0


async def test_none_entries_and_failed_tasks_are_fine():
    async def fails():
        raise RuntimeError("boom")

    failed = asyncio.create_task(fails())
    await asyncio.sleep(0)
    sleeper = asyncio.create_task(asyncio.sleep(3600))
    await cancel_and_wait([None, failed, sleeper])
    assert failed.done() and sleeper.cancelled()
