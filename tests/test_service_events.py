"""service.events: one emit for log, console and dashboard (throttled per kind), and the
bridge's events in words until their bridge is no longer wanted."""

import asyncio

from mavlink_bridge import BridgeEvent
from service.broadcast import Broadcast
from service.events import THROTTLE_S, EventFeed, describe, pump
from service.recording import EventLog, read_events


def test_every_event_is_logged_but_floods_reach_the_dashboard_throttled(tmp_path) -> None:
    wall = [0.0]
    hub = Broadcast()
    sub = hub.subscribe()
    log = EventLog(tmp_path / "e.jsonl")
    feed = EventFeed(log, hub, now=lambda: 1.5, wall=lambda: wall[0])
    for _ in range(5):
        feed.emit("fallback", "shifted: solve missed its deadline", "warning")
    wall[0] += THROTTLE_S
    feed.emit("fallback", "shifted: solve missed its deadline", "warning")
    feed.emit("mission", "idle -> preparing", "info", None, extra=1)
    log.close()
    assert len(read_events(tmp_path / "e.jsonl")) == 7
    assert [e["kind"] for e in feed.recent] == ["fallback", "fallback", "mission"]
    assert sub.queue.qsize() == 3
    assert feed.recent[-1] == {"type": "event", "t": 1.5, "kind": "mission", "vehicle": None,
                               "message": "idle -> preparing", "level": "info"}


def test_bridge_events_in_words() -> None:
    assert describe(BridgeEvent("link_lost", 3)) == "vehicle 3: link lost (no heartbeat)"
    assert describe(BridgeEvent("mode_changed", 1, {"old": "HOLD", "new": "OFFBOARD"})) == \
        "vehicle 1 mode HOLD -> OFFBOARD"
    assert describe(BridgeEvent("command_failed", 2, {"command": "arm", "detail": "denied"})) \
        == "vehicle 2: arm failed: denied"


class Bus:
    def __init__(self) -> None:
        self.queue: asyncio.Queue[BridgeEvent] = asyncio.Queue()
        self.unsubscribed = False

    def subscribe(self) -> asyncio.Queue[BridgeEvent]:
        return self.queue

    def unsubscribe(self, queue: asyncio.Queue[BridgeEvent]) -> None:
        self.unsubscribed = True


async def test_pump_emits_until_its_bridge_is_not_wanted_and_unsubscribes() -> None:
    feed = EventFeed(EventLog(None), Broadcast(), now=lambda: 0.0)
    bus, seen, wanted = Bus(), [], [True]
    two = asyncio.Event()

    def on_event(ev: BridgeEvent) -> None:
        seen.append(ev.kind)
        if len(seen) == 2:
            two.set()

    for ev in (BridgeEvent("statustext", 1, {"text": "Low battery", "severity": 4}),
               BridgeEvent("packet_error", None), BridgeEvent("link_lost", 2)):
        bus.queue.put_nowait(ev)
    task = asyncio.create_task(pump(bus, feed, wanted=lambda: wanted[0],  # type: ignore[arg-type]
                                    on_event=on_event))
    await asyncio.wait_for(two.wait(), 5)
    assert seen == ["statustext", "link_lost"]
    assert [(e["kind"], e["level"]) for e in feed.recent] == [("statustext", "warning"),
                                                              ("link_lost", "warning")]
    wanted[0] = False
    bus.queue.put_nowait(BridgeEvent("link_regained", 2))
    await asyncio.wait_for(task, 5)
    assert seen == ["statustext", "link_lost"] and bus.unsubscribed
