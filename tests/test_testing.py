"""service.testing: the service's clock in tests follows the simulated vehicles' clock."""

import itertools

import pytest

import service.testing as testing
from sim_sitl_stub.clock import MAX_TICK_WALL_S, SimClock


class FakeFleet:
    def __init__(self, time_scale: float) -> None:
        self.clock = SimClock(time_scale)


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_clock_slips_with_the_stubs_after_a_stall_and_never_goes_back(monkeypatch, scale):
    wall = {"t": 1000.0}
    monkeypatch.setattr(testing.time, "monotonic", lambda: wall["t"])
    fleet = FakeFleet(scale)
    now = testing.simulated_wall_clock(fleet)
    readings = [now()]
    wall["t"] += 0.3                       # before the stubs start: plain wall time
    readings.append(now())
    assert readings[-1] == pytest.approx(0.3)
    for _ in range(50):                    # stubs ticking every 10 ms
        fleet.clock.tick(wall["t"])
        wall["t"] += 0.005
        readings.append(now())
        wall["t"] += 0.005
    before = now()
    wall["t"] += 2.0                       # the whole process stalled for 2 s
    readings.append(now())
    fleet.clock.tick(wall["t"])
    readings.append(now())
    # The stubs' simulated time advanced MAX_TICK_WALL_S since their last tick (10 ms before
    # ``before``) for the 2 s stall, and so did the service's.
    assert readings[-1] - (before - 0.01) == pytest.approx(MAX_TICK_WALL_S)
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(readings))
    # Otherwise it runs with wall time: 0.3 s before the start, then 50 ticks of 10 ms.
    assert before == pytest.approx(0.3 + 0.5, abs=0.011)
