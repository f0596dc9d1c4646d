"""Fan-out of WebSocket messages: one bounded queue per client, the oldest dropped when full.

The control tick publishes without awaiting, so a slow or stalled client can never delay it.
"""

from __future__ import annotations

import asyncio
from typing import Any


class Subscription:
    def __init__(self, hub: Broadcast, maxsize: int) -> None:
        self.queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=maxsize)
        self.dropped = 0
        self._hub = hub

    def offer(self, message: dict[str, Any]) -> None:
        while True:
            try:
                self.queue.put_nowait(message)
                return
            except asyncio.QueueFull:
                try:
                    self.queue.get_nowait()
                    self.dropped += 1
                except asyncio.QueueEmpty:
                    pass

    async def get(self) -> dict[str, Any]:
        return await self.queue.get()

    def close(self) -> None:
        self._hub.unsubscribe(self)


class Broadcast:
    def __init__(self, maxsize: int = 32) -> None:
        self.maxsize = maxsize
        self._subs: set[Subscription] = set()

    def subscribe(self) -> Subscription:
        sub = Subscription(self, self.maxsize)
        self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        self._subs.discard(sub)

    def publish(self, message: dict[str, Any]) -> None:
        for sub in list(self._subs):
            sub.offer(message)

    @property
    def clients(self) -> int:
        return len(self._subs)
