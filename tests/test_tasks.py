"""service.tasks: cancelled tasks end even when a cancel is swallowed on the way."""

import asyncio

from service.tasks import cancel_and_wait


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
