"""Bridge events and an asyncio pub/sub that never blocks the bridge.

Each subscriber gets its own bounded queue; when it is full the oldest event is dropped (and
counted on :attr:`EventBus.dropped`) so a slow consumer loses history, not the bridge its pace.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Literal

from .types import JSONObject

EventKind = Literal["vehicle_found", "link_lost", "link_regained", "mode_changed", "armed_changed",
                    "command_failed", "statustext", "packet_error", "duplicate_sysid",
                    "position_suspect", "position_trusted"]
DEFAULT_QUEUE_SIZE = 1000


@dataclass(frozen=True)
class BridgeEvent:
    """``kind`` of event, about vehicle ``sysid`` (None for link-level events), with ``data``."""

    kind: EventKind
    sysid: int | None
    data: JSONObject = field(default_factory=dict)
    t: float = field(default_factory=time.monotonic)


class EventBus:
    """Fan-out of :class:`BridgeEvent` to bounded subscriber queues."""

    def __init__(self) -> None:
        self._queues: list[asyncio.Queue[BridgeEvent]] = []
        self.dropped: dict[int, int] = {}   # id(queue) -> events dropped from it
        self.published = 0

    def subscribe(self, maxsize: int = DEFAULT_QUEUE_SIZE) -> asyncio.Queue[BridgeEvent]:
        if maxsize <= 0:
            raise ValueError(f"maxsize must be > 0 (bounded), got {maxsize}")
        q: asyncio.Queue[BridgeEvent] = asyncio.Queue(maxsize)
        self._queues.append(q)
        self.dropped[id(q)] = 0
        return q

    def unsubscribe(self, q: asyncio.Queue[BridgeEvent]) -> None:
        if q in self._queues:
            self._queues.remove(q)
            self.dropped.pop(id(q), None)

    def publish(self, event: BridgeEvent) -> None:
        self.published += 1
        for q in self._queues:
            if q.full():
                q.get_nowait()
                self.dropped[id(q)] += 1
            q.put_nowait(event)
