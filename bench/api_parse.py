"""Request-parsing benchmark: how long the largest bodies the API accepts hold the event loop.

    python -m bench.api_parse [--repeat 30]

The API parses and validates a body on the event loop that also runs the 100 ms control tick,
so the largest body within the cap (service/bounds.py BODY_MAX_BYTES) must parse in a few
milliseconds. Each case is a body at (or near) the cap, parsed as FastAPI does (``json.loads``
then the pydantic model), plus what the route does next (a MissionSpec; a .plan's conversion to
fleet NED). Valid and invalid bodies alike: an invalid one must fail as fast. Prints median, p99
and max in ms.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from mavlink_bridge.frames import LocalTangentPlane
from service import bounds as B
from service.api.models import MissionIn, ObstacleIn
from service.mission.qgc_plan import geo_to_ned, parse_plan
from service.mission.spec import MissionSpec, Waypoint

PLANE = LocalTangentPlane(47.397742, 8.545594, 488.0)


def _plan(n: int) -> dict[str, Any]:
    items = [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": True,
              "doJumpId": i + 1, "AMSLAltAboveTerrain": None, "Altitude": 20, "AltitudeMode": 1,
              "params": [0, 0, 0, None, 47.3977 + 1e-5 * i, 8.5456, 20]} for i in range(n)]
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"items": items, "hoverSpeed": 5, "plannedHomePosition":
                        [47.397742, 8.545594, 488.0], "version": 2}}


def _mission(body: str) -> None:
    m = MissionIn.model_validate(json.loads(body))
    if m.plan is not None:
        plan = parse_plan(m.plan)
        wps = tuple(Waypoint(geo_to_ned(PLANE, w.lat, w.lon, w.alt, w.alt_ref, "w"), w.speed)
                    for w in plan.waypoints[:B.WAYPOINTS_MAX])
        MissionSpec(type="waypoints", altitude_m=20, waypoints=wps)
    else:
        MissionSpec(type=m.type, altitude_m=m.altitude_m or 5,
                    waypoints=tuple(Waypoint(tuple(w.position), w.speed) for w in m.waypoints))


def _obstacle(body: str) -> None:
    ObstacleIn.model_validate(json.loads(body))


def cases() -> dict[str, tuple[Callable[[str], None], str]]:
    wp = {"position": [1.5, -2.25, -10.0], "speed": 2.5}
    ring = [[100 * i / B.VERTICES_MAX, 0.0] for i in range(B.VERTICES_MAX)]
    filler = '{"position": [0, 0, "x"], "speed": -1}'
    bad_n = B.BODY_MAX_BYTES // (len(filler) + 2) - 10
    floats = B.BODY_MAX_BYTES // 7 - 10
    item = len(json.dumps(_plan(1)["mission"]["items"][0])) + 2
    plan_n = min(B.PLAN_ITEMS_MAX, (B.BODY_MAX_BYTES - 400) // item)
    return {
        f"mission, {B.WAYPOINTS_MAX} waypoints (valid)": (_mission, json.dumps(
            {"type": "waypoints", "altitude_m": 10, "waypoints": [wp] * B.WAYPOINTS_MAX})),
        f"mission, .plan of {plan_n} items (~cap)": (_mission, json.dumps(
            {"plan": _plan(plan_n)})),
        f"mission, {bad_n} bad waypoints (~cap, invalid)": (_mission, '{"type": "waypoints", '
                                                             '"altitude_m": 5, "waypoints": ['
                                                             + ", ".join([filler] * bad_n)
                                                             + "]}"),
        "mission, ~cap of 1e308 in a position (invalid)": (_mission, '{"altitude_m": 5, '
                                                             '"waypoints": [{"position": ['
                                                             + ", ".join(["1e308"] * floats)
                                                             + '], "speed": 1}]}'),
        f"prism, {B.VERTICES_MAX} vertices (valid)": (_obstacle, json.dumps(
            {"kind": "prism", "vertices": ring})),
        "~cap nested (invalid)": (_mission, "[" * (B.BODY_MAX_BYTES // 2 - 1)
                                  + "]" * (B.BODY_MAX_BYTES // 2 - 1)),
    }


def measure(fn: Callable[[str], None], body: str, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        with contextlib.suppress(ValidationError, ValueError, RecursionError):
            fn(body)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    print(f"{'case':52} {'bytes':>9} {'median':>8} {'p99':>8} {'max':>8}  (ms)")
    for name, (fn, body) in cases().items():
        t = sorted(measure(fn, body, args.repeat))
        p99 = t[min(len(t) - 1, int(0.99 * len(t)))]
        print(f"{name:52} {len(body):>9} {statistics.median(t):8.2f} {p99:8.2f} {t[-1]:8.2f}")


if __name__ == "__main__":
    main()
