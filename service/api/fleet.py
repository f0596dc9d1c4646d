"""/api/fleet: vehicle states and fleet-wide commands."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Request

from service.api.deps import CONTROL
from service.api.models import FleetCommand, FleetCommandResult
from service.errors import Conflict
from service.frames import vehicle_json
from service.mission.machine import ACTIVE

router = APIRouter(prefix="/api/fleet", tags=["fleet"])

OptionalCommand = Annotated[FleetCommand | None, Body()]
_OPS = {"arm": "arm", "disarm": "disarm", "takeoff": "takeoff", "land": "land", "hold": "hold"}


@router.get("")
async def get_fleet(request: Request) -> dict[str, Any]:
    rt = request.app.state.runtime
    bridge = rt.fleet_source()
    snap = bridge.snapshot()
    origin = getattr(bridge, "origin", None)
    models = getattr(rt, "vehicle_models", None)
    vehicles = []
    for s in sorted(snap):
        v = vehicle_json(snap[s])
        if models is not None:
            v["response_model"] = models.to_json(s, snap[s].autopilot)
        vehicles.append(v)
    out: dict[str, Any] = {"vehicles": vehicles,
                           "origin": list(origin) if origin is not None else None}
    stats = bridge.stats() if hasattr(bridge, "stats") else None
    if stats is not None and hasattr(stats, "candidates"):
        # Heard but not (yet) admitted: not vehicles, shown so an operator sees who is talking.
        out["candidates"] = list(stats.candidates)
        out["unadmitted_frames"] = stats.unadmitted_frames
        out["sources"] = stats.sources
    return out


@router.post("/{command}", dependencies=CONTROL, response_model=FleetCommandResult)
async def fleet_command(command: Literal["arm", "disarm", "takeoff", "land", "hold"],
                        request: Request, body: OptionalCommand = None) -> Any:
    rt = request.app.state.runtime
    if rt.replay is not None:
        raise Conflict("a replay is running: vehicle commands are disabled until it stops")
    body = body or FleetCommand()
    snap = rt.bridge.snapshot()
    ids = sorted(snap) if body.ids is None else body.ids
    unknown = [i for i in ids if i not in snap]
    if unknown:
        from service.errors import InvalidField

        raise InvalidField("ids", f"unknown vehicle id(s) {unknown}; known: {sorted(snap)}")
    _settle_with_mission(rt, command, ids, sorted(snap))
    kwargs: dict[str, Any] = {}
    if command == "takeoff":
        kwargs["altitude_m"] = body.altitude_m or rt.config.altitude_m
    outcomes = await rt.bridge.for_all(_OPS[command], ids, **kwargs)
    out = []
    for sysid in ids:
        o = outcomes.get(sysid)
        if isinstance(o, BaseException) or o is None:
            out.append({"id": sysid, "command": command, "ok": False,
                        "detail": str(o) if o is not None else "no outcome"})
            rt.emit("command_failed", f"{command} vehicle {sysid}: {o}", "error", sysid)
        else:
            out.append({"id": sysid, "command": command, "ok": bool(o.ok), "detail": o.detail})
            if not o.ok:
                rt.emit("command_failed", f"{command} vehicle {sysid}: {o.detail}", "error",
                        sysid)
    return {"outcomes": out}


def _settle_with_mission(rt: Any, command: str, ids: list[int], known: list[int]) -> None:
    """A direct fleet command while a mission owns the vehicles: hold and land for the whole
    fleet hand the vehicles to their autopilots (the mission stops sending and ends aborted);
    anything else would fight the controller or endanger an airborne vehicle, so it is refused."""
    mission = rt.mission
    if mission is None or mission.state not in ACTIVE:
        return
    state = mission.state.value
    if command in ("hold", "land"):
        if sorted(ids) != known:
            raise Conflict(f"cannot {command} part of the fleet while the mission is {state}: "
                           f"the controller flies all vehicles together; {command} the whole "
                           "fleet, or pause/abort the mission")
        mission.hand_over(f"operator sent {command} to the fleet: autopilots in control")
        return
    raise Conflict(f"cannot {command} while the mission is {state}: pause, abort or land the "
                   "mission first")
