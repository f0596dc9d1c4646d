"""QGroundControl .plan import (service/mission/qgc_plan.py): waypoint items -> the formation's
path in fleet NED, converted with the bridge's own frame; everything else refused by item."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from mavlink_bridge.frames import LocalTangentPlane
from service import bounds as B
from service.errors import InvalidField
from service.mission.qgc_plan import PlanError, parse_plan, plan_to_spec, read_plan

HOME = (47.397742, 8.545594, 488.0)
PLANE = LocalTangentPlane.from_origin(HOME)


def item(command: int, lat: float | None = None, lon: float | None = None, alt: float = 20.0,
         frame: int = 3, p1: float = 0, p2: float = 0) -> dict[str, Any]:
    # As QGroundControl 4.x writes a SimpleItem.
    return {"AMSLAltAboveTerrain": None, "Altitude": alt, "AltitudeMode": 1,
            "autoContinue": True, "command": command, "doJumpId": 1, "frame": frame,
            "params": [p1, p2, 0, None, lat, lon, alt], "type": "SimpleItem"}


def plan(*items: dict[str, Any], hover: float | None = 4.0) -> dict[str, Any]:
    mission: dict[str, Any] = {"cruiseSpeed": 15, "firmwareType": 12, "globalPlanAltitudeMode": 1,
                               "items": list(items), "plannedHomePosition": list(HOME),
                               "vehicleType": 2, "version": 2}
    if hover is not None:
        mission["hoverSpeed"] = hover
    return {"fileType": "Plan", "geoFence": {"circles": [], "polygons": [], "version": 2},
            "groundStation": "QGroundControl", "mission": mission,
            "rallyPoints": {"points": [], "version": 2}, "version": 1}


SQUARE = plan(item(22, HOME[0], HOME[1], 15),
              item(16, 47.3980, 8.5456, 20), item(178, p1=1, p2=2.5),
              item(16, 47.3980, 8.5460, 20), item(16, 47.3977, 8.5460, 508.0, frame=0),
              item(21, 47.3977, 8.5456, 0))


def test_waypoints_speeds_takeoff_and_land_are_read():
    p = parse_plan(SQUARE)
    assert [(w.lat, w.lon) for w in p.waypoints] == [(47.3980, 8.5456), (47.3980, 8.5460),
                                                    (47.3977, 8.5460)]
    assert [w.speed for w in p.waypoints] == [4.0, 2.5, 2.5]        # hoverSpeed, then 178
    assert [w.alt_ref for w in p.waypoints] == ["home", "home", "amsl"]
    assert p.takeoff_altitude_m == 15 and p.ends_with_land


def test_spec_is_in_fleet_ned_with_the_bridge_conversion():
    spec = plan_to_spec(parse_plan(SQUARE), PLANE)
    assert spec.type == "waypoints" and spec.end == "land" and spec.altitude_m == 15
    expected = [PLANE.to_ned(47.3980, 8.5456, HOME[2] + 20), PLANE.to_ned(47.3980, 8.5460,
                                                                          HOME[2] + 20),
                PLANE.to_ned(47.3977, 8.5460, 508.0)]
    for wp, want in zip(spec.waypoints, expected, strict=True):
        assert wp.position == pytest.approx(want, abs=1e-9)
    # ~33 m north of home at 20 m above it (AMSL 508 = 20 m above the 488 m home, too)
    assert spec.waypoints[0].position[0] == pytest.approx(28.9, abs=0.5)
    assert all(w.position[2] == pytest.approx(-20.0, abs=1e-6) for w in spec.waypoints)
    round_trip = PLANE.to_geodetic(*spec.waypoints[1].position)
    assert round_trip == pytest.approx((47.3980, 8.5460, HOME[2] + 20), abs=1e-9)


def test_request_settings_win_over_the_plan():
    spec = plan_to_spec(parse_plan(SQUARE), PLANE, altitude_m=12.0, end="hold", spacing_m=4)
    assert spec.altitude_m == 12.0 and spec.end == "hold" and spec.spacing_m == 4
    no_takeoff = plan(item(16, 47.3980, 8.5456, 25), item(16, 47.3981, 8.5456, 30), hover=None)
    spec = plan_to_spec(parse_plan(no_takeoff), PLANE)
    assert spec.altitude_m == 25 and spec.end == "hold"
    assert spec.waypoints[0].speed == 15.0       # no hoverSpeed: QGC's cruiseSpeed
    bare = plan(item(16, 47.3980, 8.5456), item(16, 47.3981, 8.5456), hover=None)
    del bare["mission"]["cruiseSpeed"]
    assert parse_plan(bare).waypoints[0].speed == 3.0


@pytest.mark.parametrize(("doc", "field", "words"), [
    (plan(item(16, 47.398, 8.5456), {"type": "ComplexItem", "complexItemType": "survey"}),
     "plan.mission.items.1", "ComplexItem (survey)"),
    (plan(item(16, 47.398, 8.5456), item(19, 47.398, 8.5457)), "plan.mission.items.1.command",
     "19 (NAV_LOITER_TIME) is not supported"),
    (plan(item(16, 47.398, 8.5456, frame=10)), "plan.mission.items.0.frame", "only frames"),
    (plan(item(16, None, 8.5456)), "plan.mission.items.0.params.4", "finite number"),
    (plan(item(16, 47.398, 8.5456), item(21, 47.398, 8.5456), item(16, 47.398, 8.5457)),
     "plan.mission.items.2", "land must be last"),
    (plan(item(16, 47.398, 8.5456), item(178, p2=80)), "plan.mission.items.1.params.1",
     "speed 80"),
    (plan(item(22, alt=10)), "plan.mission.items", "no NAV_WAYPOINT"),
    ({"fileType": "GeoFence"}, "plan.fileType", "not a .plan"),
    ({"fileType": "Plan", "mission": {}}, "plan.mission.items", "needs mission.items"),
    (plan(*[item(16, 47.398, 8.5456)] * (B.PLAN_ITEMS_MAX + 1)), "plan.mission.items",
     "at most"),
    ([], "plan", "JSON object"),
])
def test_what_cannot_be_flown_is_refused_naming_the_item(doc, field, words):
    with pytest.raises(PlanError) as err:
        parse_plan(doc)
    assert err.value.field == field and words in err.value.message


def test_a_waypoint_far_from_the_origin_is_refused_at_conversion():
    far = plan(item(16, 47.398, 8.5456), item(16, 48.5, 8.5456))      # ~122 km north
    with pytest.raises(InvalidField) as err:
        plan_to_spec(parse_plan(far), PLANE)
    assert err.value.field == "plan.waypoints.1" and "km from the fleet origin" in err.value.message


def test_read_plan_names_the_file(tmp_path: Path):
    good = tmp_path / "square.plan"
    good.write_text(json.dumps(SQUARE, indent=4))
    assert len(read_plan(good).waypoints) == 3
    bad = tmp_path / "broken.plan"
    bad.write_text('{"fileType": "Plan", "mission": ')
    with pytest.raises(PlanError, match=r"broken\.plan"):
        read_plan(bad)
    with pytest.raises(PlanError, match=r"nosuch\.plan"):
        read_plan(tmp_path / "nosuch.plan")
    nan = tmp_path / "nan.plan"
    nan.write_text(json.dumps(plan(item(16, math.nan, 8.5456))))
    with pytest.raises(PlanError, match="finite"):
        read_plan(nan)
