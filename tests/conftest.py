"""Shared pytest configuration and the closed-loop flight checks several test files share."""

import os

import pytest

# pymavlink picks its protocol version at import time: force MAVLink 2 before anything imports it.
os.environ.setdefault("MAVLINK20", "1")


def pytest_collection_modifyitems(config, items):
    """End-to-end flights (real sockets, stub vehicles, the service at a time scale) get one
    rerun: on a loaded 2-core machine a starved process can push a flight-quality bound (RMS,
    separation margin) over its line. A rerun shows as R in the output and is counted; a
    behaviour that fails twice still fails. The known flakes are listed in the open issues."""
    for item in items:
        if item.get_closest_marker("e2e") is not None and item.get_closest_marker("flaky") is None:
            item.add_marker(pytest.mark.flaky(reruns=1))


#: Closed-loop formation bounds of the paper cases (final / RMS shape error, m), shared by every
#: controller flown on them.
FINAL_ERROR_M = 0.5
RMS_ERROR_M = 1.0


def assert_completed_without_collision(scenario, metrics: dict) -> None:
    """Every drone reached its goal within the scenario's duration, with no collision event."""
    assert metrics["collisions"] == 0, metrics
    assert metrics["completed"], metrics
    assert metrics["time_to_goal_s"] is not None
    assert metrics["time_to_goal_s"] <= scenario.duration_s, metrics


def assert_clear_in_continuous_time(scenario, metrics: dict) -> None:
    """Clearance >= 0 and separation >= 2 R_drone, between the samples too."""
    r_drone = scenario.mpc.avoidance_params.r_drone
    assert metrics["min_clearance_m"] >= 0.0, metrics
    assert metrics["min_separation_m"] >= 2 * r_drone, metrics


def assert_formation_kept(metrics: dict) -> None:
    """Final and RMS formation error within FINAL_ERROR_M / RMS_ERROR_M."""
    assert metrics["formation_error_final_m"] < FINAL_ERROR_M, metrics
    assert metrics["formation_error_rms_m"] < RMS_ERROR_M, metrics
