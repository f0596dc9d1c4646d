"""Event pub/sub: bounded queues, oldest dropped and counted, never blocking the publisher."""

import pytest

from mavlink_bridge import BridgeEvent, EventBus


async def test_fan_out_and_drop_oldest() -> None:
    bus = EventBus()
    fast, slow = bus.subscribe(), bus.subscribe(maxsize=3)
    for i in range(10):
        bus.publish(BridgeEvent("statustext", 1, {"i": i}))
    assert fast.qsize() == 10
    assert [slow.get_nowait().data["i"] for _ in range(3)] == [7, 8, 9]
    assert bus.dropped[id(slow)] == 7 and bus.dropped[id(fast)] == 0
    bus.unsubscribe(fast)
    bus.publish(BridgeEvent("link_lost", 2))
    assert fast.qsize() == 10 and slow.qsize() == 1
    assert bus.published == 11


def test_queue_must_be_bounded() -> None:
    with pytest.raises(ValueError, match="bounded"):
        EventBus().subscribe(maxsize=0)
