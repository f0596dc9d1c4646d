"""Ending asyncio tasks for sure.

Python 3.11's ``asyncio.wait_for`` swallows a cancel that arrives while the future it waits on
is already done (it returns that result instead; fixed in 3.12). The control tick waits on its
solve that way, so a single ``cancel()`` of the control-loop task was lost whenever it landed
with a solve's result, and ``await task`` then waited for ever while the loop ticked on: the
hang of an end-to-end test's teardown on a loaded machine (where results and cancels meet in
one loop iteration far more often).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterable
from typing import Any

#: How long to wait for a cancelled task before cancelling it again.
RECANCEL_S = 0.5


async def cancel_and_wait(tasks: Iterable[asyncio.Task[Any] | None]) -> None:
    """Cancel every task and wait until each has ended, cancelling again any that carries on
    (its cancel swallowed); what the tasks raised is not propagated."""
    pending = [t for t in tasks if t is not None]
    for task in pending:
        task.cancel()
    for task in pending:
        while not task.done():
            await asyncio.wait([task], timeout=RECANCEL_S)
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
