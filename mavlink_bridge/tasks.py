"""Owned asyncio tasks: started by name, failures reported, all cancelled and awaited at close.

Cancelling is done for sure (:func:`cancel_and_wait`): Python 3.11's ``asyncio.wait_for``
swallows a cancel that arrives while the future it waits on is already done (it returns that
result instead; fixed in 3.12). The control tick waits on its solve that way, so a single
``cancel()`` of the control-loop task was lost whenever it landed with a solve's result, and
``await task`` then waited for ever while the loop ticked on: the hang of an end-to-end test's
teardown on a loaded machine (where results and cancels meet in one iteration far more often).

One object of this kind holds every task the bridge starts, and another every task the service's
runtime starts, so neither can leave a task running after its ``stop()``. A task that must not
end (the control loop) runs under :meth:`TaskSupervisor.supervise`, which starts it again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable, Coroutine, Iterable, Iterator

log = logging.getLogger(__name__)

#: How long to wait for a cancelled task before cancelling it again.
RECANCEL_S = 0.5

FailureHandler = Callable[[asyncio.Task[None], BaseException], None]


async def cancel_and_wait(tasks: Iterable[asyncio.Task[None] | None]) -> None:
    """Cancel every task and wait until each has ended, cancelling again any that carries on
    (its cancel swallowed); what the tasks raised is not propagated (it is logged where they
    are owned)."""
    pending = [t for t in tasks if t is not None]
    for task in pending:
        task.cancel()
    for task in pending:
        while not task.done():
            await asyncio.wait([task], timeout=RECANCEL_S)
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task


class TaskSupervisor:
    """The tasks of one owner (``name`` is used in log lines)."""

    def __init__(self, name: str, on_failure: FailureHandler | None = None) -> None:
        self.name = name
        self.on_failure = on_failure
        self._tasks: set[asyncio.Task[None]] = set()

    def __len__(self) -> int:
        return len(self._tasks)

    def __iter__(self) -> Iterator[asyncio.Task[None]]:
        return iter(list(self._tasks))

    def spawn(self, coro: Coroutine[object, object, None], name: str) -> asyncio.Task[None]:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is None:
            return
        log.error("%s task %s failed: %r", self.name, task.get_name(), exc, exc_info=exc)
        if self.on_failure is not None:
            self.on_failure(task, exc)

    def supervise(self, run: Callable[[], Awaitable[None]], name: str, *, restart_s: float,
                  on_end: Callable[[str], None]) -> asyncio.Task[None]:
        """Run ``run()`` as task ``name``; should it ever end (returned or raised), tell
        ``on_end`` why and start it again after ``restart_s``. Only cancellation stops it."""
        async def forever() -> None:
            while True:
                try:
                    await run()
                    why = "returned"
                except Exception as exc:
                    why = f"failed: {exc!r}"
                    log.exception("%s task %s failed", self.name, name)
                on_end(why)
                await asyncio.sleep(restart_s)

        return self.spawn(forever(), name)

    async def close(self) -> None:
        """Cancel every task and wait for each to end (what they raise is already logged)."""
        await cancel_and_wait(list(self._tasks))
        self._tasks.clear()
