"""The obstacles the controller knows about: scenario, operator (API) and lost vehicles.

Positions are in fleet NED; an obstacle with a velocity moves (its position is advanced from
the time it was last set). A lost vehicle is a static circle covering where it was last seen and
where it could have coasted to (see :func:`lost_vehicle_record`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Literal

from service import bounds as B
from service.errors import InvalidField, NotFound
from service.mpc import Cylinder, Prism

ObstacleKind = Literal["cylinder", "prism"]
ObstacleSource = Literal["scenario", "api", "lost_vehicle", "vehicle"]


class ObstacleNotFound(NotFound):
    """No obstacle with this id (HTTP 404)."""


class ObstacleInvalid(InvalidField):
    """Obstacle geometry is not acceptable (HTTP 422)."""


@dataclass(frozen=True)
class ObstacleRecord:
    id: str
    kind: ObstacleKind
    center: tuple[float, float] | None = None
    radius: float | None = None
    vertices: tuple[tuple[float, float], ...] | None = None
    velocity: tuple[float, float] = (0.0, 0.0)
    z_min: float | None = None
    z_max: float | None = None
    source: ObstacleSource = "api"
    t_set: float = 0.0                 # service time the geometry refers to
    coast_until: float | None = None   # lost vehicles: stop moving after this time
    sysid: int | None = None           # lost vehicles: whose

    def at(self, t: float, shift: tuple[float, float] = (0.0, 0.0)) -> ObstacleRecord:
        """Geometry at time ``t`` (moved by its velocity), with ``shift`` added."""
        t_end = t if self.coast_until is None else min(t, self.coast_until)
        dt = max(0.0, t_end - self.t_set)
        dx, dy = self.velocity[0] * dt + shift[0], self.velocity[1] * dt + shift[1]
        moving = self.coast_until is None or t < self.coast_until
        velocity = self.velocity if moving else (0.0, 0.0)
        if self.kind == "cylinder":
            assert self.center is not None
            return replace(self, center=(self.center[0] + dx, self.center[1] + dy),
                           velocity=velocity, t_set=t, coast_until=None)
        assert self.vertices is not None
        return replace(self, vertices=tuple((x + dx, y + dy) for x, y in self.vertices),
                       velocity=velocity, t_set=t, coast_until=None)

    def to_mpc(self) -> Cylinder | Prism:
        z_min = -math.inf if self.z_min is None else self.z_min
        z_max = math.inf if self.z_max is None else self.z_max
        if self.kind == "cylinder":
            assert self.center is not None and self.radius is not None
            return Cylinder(id=self.id, center=self.center, radius=self.radius,
                            velocity=self.velocity, z_min=z_min, z_max=z_max)
        assert self.vertices is not None
        return Prism(id=self.id, vertices=self.vertices, velocity=self.velocity,
                     z_min=z_min, z_max=z_max)


def validate(record: ObstacleRecord) -> ObstacleRecord:
    """Check geometry here so a bad obstacle is refused at the API, not at the next solve.

    Every number is finite and within service/bounds.py, so nothing stored can overflow when
    it is moved by its velocity (a 1e308 m/s obstacle once reached inf and ended the loop)."""
    if record.kind == "cylinder":
        if record.center is None:
            raise ObstacleInvalid("center", "required for a cylinder")
        if len(record.center) != 2 or not B.horizontal_ok(*record.center):
            raise ObstacleInvalid("center", f"must be finite and within {B.HORIZONTAL_M:.0f} m "
                                  "of the origin")
        if record.radius is None or not B.within(record.radius, 1e-9, B.OBSTACLE_RADIUS_MAX_M):
            raise ObstacleInvalid("radius", f"must be > 0 and <= {B.OBSTACLE_RADIUS_MAX_M} for a "
                                  f"cylinder, got {record.radius}")
    else:
        if record.vertices is None or len(record.vertices) < 3:
            raise ObstacleInvalid("vertices", "a prism needs at least 3")
        if len(record.vertices) > B.VERTICES_MAX:
            raise ObstacleInvalid("vertices", f"{len(record.vertices)}: at most {B.VERTICES_MAX}")
        for i, v in enumerate(record.vertices):
            if len(v) != 2 or not B.horizontal_ok(*v):
                raise ObstacleInvalid(f"vertices.{i}", f"must be finite and within "
                                      f"{B.HORIZONTAL_M:.0f} m of the origin")
    if (len(record.velocity) != 2 or not B.finite(record.velocity)
            or math.hypot(*record.velocity) > B.OBSTACLE_SPEED_MAX_MPS):
        raise ObstacleInvalid("velocity", f"speed must be finite and <= "
                              f"{B.OBSTACLE_SPEED_MAX_MPS} m/s")
    for name in ("z_min", "z_max"):
        z = getattr(record, name)
        if z is not None and not B.within(z, B.DOWN_MIN_M, B.DOWN_MAX_M):
            raise ObstacleInvalid(name, f"must be finite and within [{B.DOWN_MIN_M}, "
                                  f"{B.DOWN_MAX_M}] m")
    if record.z_min is not None and record.z_max is not None and record.z_min >= record.z_max:
        raise ObstacleInvalid("z_min", f"{record.z_min} must be below z_max {record.z_max}")
    try:
        record.to_mpc()
    except ValueError as exc:
        raise ObstacleInvalid("vertices" if record.kind == "prism" else "center", str(exc)) from exc
    return record


def from_mpc(obstacle: Cylinder | Prism, source: ObstacleSource = "scenario") -> ObstacleRecord:
    z_min = None if math.isinf(obstacle.z_min) else float(obstacle.z_min)
    z_max = None if math.isinf(obstacle.z_max) else float(obstacle.z_max)
    velocity = (float(obstacle.velocity[0]), float(obstacle.velocity[1]))
    if isinstance(obstacle, Cylinder):
        return ObstacleRecord(obstacle.id, "cylinder", center=tuple(map(float, obstacle.center)),
                              radius=float(obstacle.radius), velocity=velocity, z_min=z_min,
                              z_max=z_max, source=source)
    vertices = tuple((float(x), float(y)) for x, y in obstacle.vertices)
    return ObstacleRecord(obstacle.id, "prism", vertices=vertices, velocity=velocity,
                          z_min=z_min, z_max=z_max, source=source)


def lost_vehicle_record(sysid: int, position: tuple[float, float, float],
                        velocity: tuple[float, float, float], radius: float, t_seen: float,
                        coast_s: float) -> ObstacleRecord:
    """A vehicle we no longer hear from, last seen at service time ``t_seen``.

    Where a silent vehicle goes is unknown: one that crashed stays put, one whose autopilot
    keeps flying coasts on (PX4's offboard-loss failsafe brakes to a hold after about a second).
    The obstacle is therefore the circle covering both: centred halfway along the ``coast_s``
    of travel at its last velocity, radius ``radius`` (2 r_drone + margin) plus half that
    distance. It does not move after that.
    """
    vx, vy = float(velocity[0]), float(velocity[1])
    half = 0.5 * coast_s * math.hypot(vx, vy)
    centre = (position[0] + 0.5 * coast_s * vx, position[1] + 0.5 * coast_s * vy)
    return ObstacleRecord(f"lost-{sysid}", "cylinder", center=centre, radius=radius + half,
                          source="lost_vehicle", t_set=t_seen, sysid=sysid)


def vehicle_record(sysid: int, position: tuple[float, float, float],
                   velocity: tuple[float, float, float], radius: float, age_s: float,
                   t: float, why: str = "uncontrolled") -> ObstacleRecord:
    """A vehicle we hear from but do not fly (foreign, out of OFFBOARD/GUIDED): a moving
    obstacle at its reported position and velocity, valid at service time ``t``.

    ``radius`` is 2 r_drone + margin (two bodies and the margin); its position is ``age_s``
    old, so it is moved on by that much, and the radius grows by the distance it could have
    gone off that velocity meanwhile (1 m/s^2 of unmodelled acceleration) plus a 0.2 m floor
    for GPS noise. Its vertical extent is the same radius above and below it: a vehicle below
    or above the formation does not block the whole column of air.
    """
    vx, vy, vz = (float(c) for c in velocity)
    age = max(0.0, float(age_s))
    r = radius + 0.2 + 0.5 * age * age
    x, y, z = position[0] + vx * age, position[1] + vy * age, position[2] + vz * age
    return ObstacleRecord(f"{why}-{sysid}", "cylinder", center=(x, y), radius=r,
                          velocity=(vx, vy), z_min=z - r, z_max=z + r, source="vehicle",
                          t_set=t, sysid=sysid)


class ObstacleStore:
    """All known obstacles by id. ``now`` is the service clock (simulated seconds)."""

    def __init__(self) -> None:
        self._items: dict[str, ObstacleRecord] = {}
        self._ids = itertools.count(1)
        self.scenario_shift: tuple[float, float] = (0.0, 0.0)

    def _shift(self, rec: ObstacleRecord) -> tuple[float, float]:
        return self.scenario_shift if rec.source == "scenario" else (0.0, 0.0)

    def load_scenario(self, obstacles: tuple[Cylinder | Prism, ...], t0: float = 0.0,
                      shift: tuple[float, float] = (0.0, 0.0)) -> None:
        """Replace the scenario obstacles; ``t0`` is the service time of the scenario's t = 0."""
        for key in [k for k, v in self._items.items() if v.source == "scenario"]:
            del self._items[key]
        for obstacle in obstacles:
            rec = replace(from_mpc(obstacle, "scenario"), t_set=t0)
            self._items[rec.id] = rec
        self.scenario_shift = shift

    def list(self, now: float) -> list[ObstacleRecord]:
        return [rec.at(now, self._shift(rec)) for rec in self._items.values()]

    def get(self, obstacle_id: str, now: float) -> ObstacleRecord:
        rec = self._items.get(obstacle_id)
        if rec is None:
            raise ObstacleNotFound(f"no obstacle with id {obstacle_id!r}")
        return rec.at(now, self._shift(rec))

    def add(self, record: ObstacleRecord, now: float) -> ObstacleRecord:
        new_id = record.id or f"obs-{next(self._ids)}"
        while not record.id and new_id in self._items:
            new_id = f"obs-{next(self._ids)}"
        rec = validate(replace(record, id=new_id, t_set=now, source=record.source))
        self._items[rec.id] = rec
        return rec

    def put(self, obstacle_id: str, record: ObstacleRecord, now: float) -> ObstacleRecord:
        old = self._items.get(obstacle_id)
        if old is None:
            raise ObstacleNotFound(f"no obstacle with id {obstacle_id!r}")
        shift = self._shift(old)
        # The operator gives positions as displayed (shift included); store unshifted.
        rec = replace(record, id=obstacle_id, source=old.source, t_set=now, sysid=old.sysid)
        if rec.center is not None:
            rec = replace(rec, center=(rec.center[0] - shift[0], rec.center[1] - shift[1]))
        if rec.vertices is not None:
            rec = replace(rec, vertices=tuple((x - shift[0], y - shift[1])
                                              for x, y in rec.vertices))
        self._items[obstacle_id] = validate(rec)
        return self.get(obstacle_id, now)

    def delete(self, obstacle_id: str) -> None:
        if self._items.pop(obstacle_id, None) is None:
            raise ObstacleNotFound(f"no obstacle with id {obstacle_id!r}")

    def add_lost_vehicle(self, sysid: int, position: tuple[float, float, float],
                         velocity: tuple[float, float, float], radius: float, t_seen: float,
                         coast_s: float) -> ObstacleRecord:
        rec = lost_vehicle_record(sysid, position, velocity, radius, t_seen, coast_s)
        self._items[rec.id] = rec
        return rec

    def remove_lost_vehicle(self, sysid: int) -> bool:
        return self._items.pop(f"lost-{sysid}", None) is not None

    def lost_sysids(self) -> set[int]:
        return {r.sysid for r in self._items.values()
                if r.source == "lost_vehicle" and r.sysid is not None}

    def for_solver(self, now: float) -> list[Cylinder | Prism]:
        return [rec.to_mpc() for rec in self.list(now)]

    def count(self, source: ObstacleSource) -> int:
        """How many stored obstacles came from ``source`` (the API caps operator obstacles)."""
        return sum(1 for r in self._items.values() if r.source == source)
