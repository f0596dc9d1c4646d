"""service.control.overload: a controller that cannot keep up is reported once per episode (and
not once per late tick), and the loop wires it in."""

from types import SimpleNamespace

import pytest
from test_control_loop import make_loop

from service.control.overload import OverloadMonitor
from service.status import health


def _times():
    return {"median": 880.0, "p95": 1400.0, "p99": 1440.0, "max": 1447.0}


def test_one_event_when_most_solves_are_late_and_one_when_it_keeps_up_again() -> None:
    mon = OverloadMonitor(window=10, enter=0.3, leave=0.1)
    changes = [mon.observe(i % 2 == 0, _times, 80.0) for i in range(40)]  # half of them late
    said = [c for c in changes if c is not None]
    assert len(said) == 1 and said[0][0] == "warning" and mon.overloaded
    assert "5 of the last 10 solves missed their 80 ms deadline" in said[0][1]
    assert "median 880 ms" in said[0][1] and "max 1447 ms" in said[0][1]
    assert mon.cause() == said[0][1]
    # Under the lower threshold only once the window has mostly caught up (no flapping).
    after = [mon.observe(False, _times, 80.0) for _ in range(10)]
    ups = [c for c in after if c is not None]
    assert len(ups) == 1 and ups[0][0] == "info" and not mon.overloaded
    assert after.index(ups[0]) == 6           # 1 late of 10 left: at the leave threshold
    assert mon.cause() is not None and mon.cause().startswith("earlier, controller overloaded")
    assert mon.episodes == 1


def test_a_few_late_solves_are_no_overload() -> None:
    mon = OverloadMonitor(window=10, enter=0.3, leave=0.1)
    assert all(mon.observe(i % 5 == 0, _times, 80.0) is None for i in range(100))  # 20 % late
    assert not mon.overloaded and mon.cause() is None


def test_thresholds_are_checked() -> None:
    with pytest.raises(ValueError, match="leave"):
        OverloadMonitor(window=10, enter=0.1, leave=0.2)
    with pytest.raises(ValueError, match="window"):
        OverloadMonitor(window=0)


async def test_the_loop_reports_the_overload_once_instead_of_every_late_tick() -> None:
    # The second solve blocks the solver thread: every tick after it is late.
    loop, _fleet, worker, release, events = make_loop(["ok", "slow"])
    loop.overload = OverloadMonitor(window=4, enter=0.5, leave=0.0)
    try:
        for _ in range(12):
            await loop.step()
        kinds = [kind for kind, _ in events]
        assert kinds.count("controller_overloaded") == 1
        assert loop.metrics.overloaded and loop.metrics.as_dict()["controller_overloaded"]
        # The late ticks before the overload was declared are reported, none after it.
        first = kinds.index("controller_overloaded")
        assert "fallback" in kinds[:first] and "fallback" not in kinds[first:]
        assert loop.metrics.late_solves >= 10       # still every one of them counted
        # GET /api/health says so: degraded, with the reason.
        loop.running = True
        loop.supervision.last_good_tick_wall = loop.clock()
        dog = SimpleNamespace(stalled=False, stall_s=1.0, reason=None, stalls=0)
        h = health(loop, dog, {}, "flying", None, restarts=0)
        assert h["status"] == "degraded" and h["solver"]["overloaded"]
        assert any(r.startswith("controller overloaded") for r in h["reasons"])
        release.set()
        for _ in range(12):
            await loop.step()
        back = [msg for kind, msg in events if kind == "controller_overloaded"]
        assert len(back) == 2 and back[1].startswith("controller keeping up again")
        assert not loop.metrics.overloaded
        assert not health(loop, dog, {}, "flying", None, restarts=0)["solver"]["overloaded"]
    finally:
        release.set()
        worker.close()
