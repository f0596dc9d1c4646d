"""service.frames: the WS state frame of one tick, and the reference path sent only when the
plan changes or a while has passed."""

from types import SimpleNamespace

import numpy as np
from fake_station import vehicle_state

from mavlink_bridge import VehicleState
from service.control.loop import TickReport
from service.control.metrics import LoopMetrics
from service.control.obstacles import ObstacleStore
from service.frames import PATH_EVERY_TICKS, PathThrottle, state_frame


def vehicle(sysid: int, position: list[float]) -> VehicleState:
    return vehicle_state(sysid, position, [1.0, 0.0, 0.0], armed=True, flying=True)


def plan() -> SimpleNamespace:
    return SimpleNamespace(path=lambda n: np.zeros((n, 3)))


def report(tick: int) -> TickReport:
    snap = {2: vehicle(2, [1.0, 2.0, -3.0]), 1: vehicle(1, [0.0, 0.0, -3.0])}
    return TickReport(tick=tick, t=tick / 10, snapshot=snap, sysids=(1, 2),
                      inputs={1: [3.0, 4.0, 0.0], 2: [0.0, 0.0, 0.0]}, plans={1: [[0.0] * 3]},
                      ref_position=[0.0, 0.0, -3.0], ref_velocity=[1.0, 0.0, 0.0], obstacles=[],
                      source="solve", warnings=[])


def test_the_path_goes_out_on_a_new_plan_and_every_so_many_ticks() -> None:
    paths = PathThrottle()
    a, b = plan(), plan()
    assert paths.due(0, a)[0]
    assert not paths.due(1, a)[0]
    assert paths.due(2, b)[0]                       # a new plan
    assert not paths.due(PATH_EVERY_TICKS + 1, b)[0]
    assert paths.due(PATH_EVERY_TICKS + 2, b)[0]    # a client that joined meanwhile gets it
    assert paths.due(PATH_EVERY_TICKS + 3, None) == (True, None)


def test_state_frame_lists_vehicles_in_order_with_their_inputs() -> None:
    metrics = LoopMetrics(tick_hz=10.0, deadline_ms=80.0)
    metrics.solve_ms.add(5.0)
    frame = state_frame(report(7), metrics=metrics, plan=plan(), mission_plan=None,
                        mission_state="flying", progress=0.25, obstacles=ObstacleStore(),
                        sensing_range_m=15.0, replay=None, paths=PathThrottle())
    assert frame["type"] == "state" and frame["tick"] == 7
    assert [v["id"] for v in frame["vehicles"]] == [1, 2]
    assert frame["vehicles"][0]["input"] == [3.0, 4.0, 0.0]
    assert frame["metrics"]["input_norms"] == {"1": 5.0, "2": 0.0}
    assert frame["metrics"]["solve_ms"] == 5.0 and frame["metrics"]["source"] == "solve"
    assert len(frame["reference"]["path"]) == 120
    assert frame["mission"] == {"state": "flying", "progress": 0.25}
    assert frame["plans"] == {"1": [[0.0, 0.0, 0.0]]} and frame["waypoints"] == []
