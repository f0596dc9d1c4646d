"""Stage 2 of the tick: the obstacles, gathered, converted and sensed once.

``gather`` collects what is near any vehicle (the spatial index: far obstacles cost nothing),
the demand's moving vehicles and the stale ones; ``scored`` converts them once to the core's
geometry for the safety metrics; ``for_solve`` takes them at the time the setpoints act,
computes each vehicle's clearance to each obstacle once, keeps those within sensing range
(the sensing of Sec. II-C) and cuts back any the fleet already is too close to
(service.control.recovery) with the same clearances.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from service.control.demand import ControlDemand
from service.control.obstacles import (
    ObstacleRecord,
    ObstacleStore,
    inflated,
    lost_vehicle_record,
)
from service.control.recovery import recover_start
from service.control.snapshot import Selection, Snapshot, xyz
from service.mpc import AvoidanceParams, Cylinder, Prism, clearance

Obstacle = Cylinder | Prism

LOST_COAST_S = 1.0      # a vehicle gone silent may coast on this long (simulated s)
NEARBY_MARGIN_M = 10.0  # obstacles this far beyond sensing range are in the frames (display)
#: Sources of obstacles that are vehicles: not scored as obstacles (the separation is).
VEHICLE_SOURCES = ("lost_vehicle", "vehicle")


def stale_obstacle(snap: Snapshot, sysid: int, params: AvoidanceParams) -> ObstacleRecord:
    """A vehicle whose telemetry stopped but whose link is not yet declared lost, where it must
    be now (coasting on from its last fix)."""
    state = snap.states[sysid]
    t_seen = snap.t - snap.wall_age(sysid) * snap.time_scale
    rec = lost_vehicle_record(state.sysid, xyz(state.position), xyz(state.velocity),
                              2.0 * params.r_drone + params.margin, t_seen, LOST_COAST_S)
    return rec.at(snap.t)


def gather(store: ObstacleStore, demand: ControlDemand, snap: Snapshot, selection: Selection,
           params: AvoidanceParams) -> list[ObstacleRecord]:
    """Every obstacle of this tick at its time: near the fleet, the demand's, the stale."""
    out: list[ObstacleRecord] = [
        *store.near(snap.t, snap.positions(), params.sensing_range + NEARBY_MARGIN_M)]
    out.extend(rec.at(snap.t) for rec in demand.obstacles)
    known_lost = store.lost_sysids()
    # Telemetry stopped but the link is not yet declared lost: fly around where it must be
    # now rather than plan with a frozen state.
    out.extend(stale_obstacle(snap, s, params) for s in selection.stale if s not in known_lost)
    return out


def converted(records: Sequence[ObstacleRecord]) -> list[Obstacle]:
    """The records in the core's geometry (once per tick)."""
    return [rec.to_mpc() for rec in records]


def scored(records: Sequence[ObstacleRecord], geometry: Sequence[Obstacle]) -> list[Obstacle]:
    """The obstacles the safety metrics score (vehicles are scored by separation instead)."""
    return [g for rec, g in zip(records, geometry, strict=True)
            if rec.source not in VEHICLE_SOURCES]


@dataclass(frozen=True)
class SolveObstacles:
    visible: tuple[Obstacle, ...]        # what the solve plans around
    notes: tuple[str, ...]               # obstacles cut back or left out (recovery)
    cuts: Mapping[str, Obstacle]         # this tick's cuts, by id, for the next tick


def for_solve(records: Sequence[ObstacleRecord], geometry: Sequence[Obstacle], t: float,
              lead: float, positions: np.ndarray, params: AvoidanceParams,
              previous_cuts: Mapping[str, Obstacle], grow_m: float = 0.0) -> SolveObstacles:
    """The obstacles a solve from ``positions`` (N, 3) sees, ``lead`` s after ``t``, each
    grown by ``grow_m`` (how far the vehicles may be off their predicted start)."""
    moved = list(geometry) if not lead else converted([rec.at(t + lead) for rec in records])
    if grow_m > 0.0:
        moved = [inflated(o, grow_m) for o in moved]
    n = positions.shape[0]
    cl = (np.stack([np.asarray(clearance(o, positions), float) for o in moved], axis=1)
          if moved else np.zeros((n, 0)))
    seen = [m for m in range(len(moved)) if float(np.min(cl[:, m])) <= params.sensing_range]
    cuts: dict[str, Obstacle] = {}
    recovered, notes = recover_start([moved[m] for m in seen], positions, params.r_drone,
                                     params.margin, previous_cuts, cuts,
                                     clearances=cl[:, seen])
    return SolveObstacles(tuple(recovered), tuple(notes), cuts)
