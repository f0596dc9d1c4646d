"""service.broadcast: a slow WebSocket client loses old messages, never stalls the publisher."""

from service.broadcast import Broadcast


async def test_slow_client_drops_oldest_and_publisher_never_waits():
    hub = Broadcast(maxsize=3)
    slow = hub.subscribe()
    fast = hub.subscribe()
    for i in range(10):
        hub.publish({"tick": i})            # synchronous: never awaits a client
        assert (await fast.get())["tick"] == i
    assert slow.dropped == 7
    assert [(await slow.get())["tick"] for _ in range(3)] == [7, 8, 9]   # the newest kept
    slow.close()
    hub.publish({"tick": 10})
    assert hub.clients == 1 and slow.queue.empty()
