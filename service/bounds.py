"""Physical bounds of every number an operator can give the service (docs/api.md, "Bounds").

One table, used by the API models (refused at the edge with a 422 naming the field), by the
mission description and by the obstacle store (so nothing outside it is ever stored, whichever
way it came in). The bounds are generous for a real fleet and tight enough that no product of
them overflows a float or stalls a tick: a position is within 100 km of the fleet origin, an
obstacle moves at most at 100 m/s, and the counts keep a request body and a solve small.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

# Positions (fleet NED, m): north/east of the origin, and down (altitude = -z).
HORIZONTAL_M = 100_000.0
DOWN_MIN_M = -10_000.0            # 10 km above the origin
DOWN_MAX_M = 10_000.0
ALTITUDE_MAX_M = 500.0            # formation / take-off altitude above the origin
OFFSET_MAX_M = 1_000.0            # formation offset from the reference point

# Motion.
SPEED_MAX_MPS = 30.0              # a mission leg
OBSTACLE_SPEED_MAX_MPS = 100.0    # an operator-given moving obstacle
OBSTACLE_RADIUS_MAX_M = 10_000.0

# Controller settings.
HORIZON_MAX = 200
MAX_ITER_MAX = 10_000
WEIGHT_MAX = 1e6                  # q_pos, q_vel, r, qn_scale
PENALTY_WEIGHT_MAX = 1e9          # penalty_weight, barrier_weight
ACCEL_MAX_MPS2 = 50.0             # limits.a_max
VEL_MAX_MPS = 50.0                # limits.v_max
JERK_MAX_MPS3 = 1_000.0           # limits.jerk_max
DRONE_RADIUS_MAX_M = 10.0         # avoidance_params.r_drone
DISTANCE_MAX_M = 1_000.0          # margin, l_danger, l_allowed, trust_region
SENSING_RANGE_MAX_M = 10_000.0

# Replay.
REPLAY_SPEED_MAX = 100.0
REPLAY_POSITION_MAX_S = 1e7       # ~115 days
RECORDING_NAME_MAX = 200          # file names stay below NAME_MAX (255) with their suffixes

# Counts.
WAYPOINTS_MAX = 1_000
VERTICES_MAX = 1_000
OBSTACLES_MAX = 10_000            # operator-added obstacles stored at once
VEHICLES_MAX = 254                # MAVLink system ids 1..254
PLAN_ITEMS_MAX = 1_000            # items of an imported QGroundControl .plan

# Request bodies (bytes). json.loads and pydantic hold the GIL, so parsing in a thread would not
# free the control loop: the cap itself keeps the parse short. 256 KiB parses and validates in
# under ~10 ms even when every byte is wrong (bench/api_parse.py), and holds a 1,000-waypoint
# mission (~50 kB) or a pretty-printed QGC .plan of ~500 items.
BODY_MAX_BYTES = 262_144


def finite(values: Iterable[float]) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


def within(value: float, lo: float, hi: float) -> bool:
    """``lo <= value <= hi`` and finite (NaN fails every comparison, so it fails here too)."""
    return isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi


def horizontal_ok(x: float, y: float) -> bool:
    return within(x, -HORIZONTAL_M, HORIZONTAL_M) and within(y, -HORIZONTAL_M, HORIZONTAL_M)


def position_ok(p: tuple[float, ...]) -> bool:
    return len(p) == 3 and horizontal_ok(p[0], p[1]) and within(p[2], DOWN_MIN_M, DOWN_MAX_M)
