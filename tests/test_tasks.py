"""mavlink_bridge.tasks: owned tasks are reported when they fail, restarted when supervised,
and all cancelled and awaited by close()."""

import asyncio

from mavlink_bridge.tasks import TaskSupervisor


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
