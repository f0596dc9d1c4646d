"""Owned asyncio tasks: started by name, failures reported, all cancelled and awaited at close.

One object of this kind holds every task the bridge starts, and another every task the service's
runtime starts, so neither can leave a task running after its ``stop()``. A task that must not
end (the control loop) runs under :meth:`TaskSupervisor.supervise`, which starts it again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable, Coroutine, Iterator

log = logging.getLogger(__name__)

FailureHandler = Callable[[asyncio.Task[None], BaseException], None]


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
        """Cancel every task and wait for each to finish (what they raise is already logged)."""
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
