"""The obstacles the controller knows about: scenario, operator (API) and lost vehicles.

Positions are in fleet NED; an obstacle with a velocity moves (its position is advanced from
the time it was last set). A lost vehicle is a static circle covering where it was last seen and
where it could have coasted to (see :func:`lost_vehicle_record`).

What the tick asks (:meth:`ObstacleStore.near`) costs what is *near*, not what is stored: a
KD-tree over the obstacles' centres at the index's reference time, queried with the range plus
the largest indexed obstacle's reach plus how far the fastest one can have moved since. The
index is immutable and replaced whole (copy-on-write): it is rebuilt in a worker thread by
:meth:`ObstacleStore.maintain` after changes, and the changes since the published index are an
overlay the query checks one by one, so the tick never waits for a lock or a rebuild. A rare
very large or very fast obstacle is kept out of the tree (it would widen every query) and
checked at every query.
"""

from __future__ import annotations

import asyncio
import builtins
import contextlib
import itertools
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np
from scipy.spatial import cKDTree

from service import bounds as B
from service.errors import Conflict, InvalidField, NotFound
from service.mpc import Cylinder, Prism, clearance

ObstacleKind = Literal["cylinder", "prism"]
ObstacleSource = Literal["scenario", "api", "lost_vehicle", "vehicle"]

BIG_REACH_M = 50.0       # obstacles reaching further than this from their centre: not indexed
FAST_MPS = 30.0          # ... nor faster than this (both would widen every query)
REBASE_M = 20.0          # rebuild once the fastest indexed obstacle may have moved this far
MIN_REBUILD_S = 0.25     # wall s between rebuilds (coalesces bursts of API changes)
MAINTAIN_CHECK_S = 0.5   # wall s between checks for a time-based rebase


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
        center = (float(obstacle.center[0]), float(obstacle.center[1]))
        return ObstacleRecord(obstacle.id, "cylinder", center=center,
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


def vehicle_footprint(r_drone: float, margin: float) -> float:
    """How far another vehicle's centre is kept from a vehicle's: two bodies and the margin
    (the radius of a lost or uncontrolled vehicle as an obstacle)."""
    return 2.0 * r_drone + margin


class VehicleStateLike(Protocol):
    """What the policy reads of a vehicle's last state (a mavlink_bridge VehicleState)."""

    @property
    def position(self) -> tuple[float, float, float] | None: ...

    @property
    def velocity(self) -> tuple[float, float, float] | None: ...

    @property
    def last_position_time(self) -> float: ...


class LostVehicles:
    """The lost-vehicle policy: a vehicle the mission flies whose link is lost becomes an
    obstacle (:func:`lost_vehicle_record`, footprint :func:`vehicle_footprint`) until its link
    is back; while the mission flies the fleet it cannot be removed by hand.

    ``now`` is service time; positions were stamped by ``wall`` (the bridge's monotonic clock),
    which runs ``time_scale`` times slower than service time with sped-up stubs.
    """

    def __init__(self, store: ObstacleStore, *, safety: Callable[[], tuple[float, float]],
                 now: Callable[[], float], coast_s: float, time_scale: float = 1.0,
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.store = store
        self.safety = safety          # (r_drone, margin) of the controller settings now
        self.now = now
        self.coast_s = coast_s
        self.time_scale = time_scale
        self.wall = wall

    def lost(self, sysid: int, state: VehicleStateLike | None) -> ObstacleRecord | None:
        """Vehicle ``sysid`` of the mission is lost: the obstacle stored for it (None: it never
        reported a position, so there is nothing to avoid)."""
        if state is None or state.position is None:
            return None
        velocity = state.velocity or (0.0, 0.0, 0.0)
        # Last seen when its last position arrived, not now: the link is declared lost only
        # after the heartbeat timeout.
        age = max(0.0, self.wall() - state.last_position_time) * self.time_scale
        return self.store.add_lost_vehicle(sysid, state.position, velocity,
                                           vehicle_footprint(*self.safety()),
                                           self.now() - age, self.coast_s)

    def regained(self, sysid: int) -> bool:
        """Vehicle ``sysid`` is heard again: True if it was an obstacle and no longer is."""
        return self.store.remove_lost_vehicle(sysid)

    def check_removable(self, obstacle_id: str, flying: bool) -> None:
        """Refuse (409) removing a lost vehicle while the mission flies the fleet."""
        rec = self.store.get(obstacle_id, self.now())
        if rec.source == "lost_vehicle" and flying:
            raise Conflict(f"{obstacle_id} is a lost vehicle: it cannot be removed while flying")


Geometry = tuple[float, float, float, float, float, float, float, bool]


def geometry(rec: ObstacleRecord) -> Geometry | None:
    """What the index needs of a record, computed once when it is stored: (x, y) of its centre
    at ``t_set``, its reach from there (m), velocity, ``t_set``, coasting end (inf: none), and
    whether the scenario shift applies. None when it cannot be computed (malformed record)."""
    try:
        if rec.kind == "cylinder":
            assert rec.center is not None
            x, y, r = float(rec.center[0]), float(rec.center[1]), float(rec.radius or 0.0)
        else:
            v = np.asarray(rec.vertices, float).reshape(-1, 2)
            c = v.mean(axis=0)
            x, y, r = float(c[0]), float(c[1]), float(np.max(np.linalg.norm(v - c, axis=1)))
        vx, vy = float(rec.velocity[0]), float(rec.velocity[1])
    except (TypeError, ValueError, AssertionError, OverflowError, IndexError):
        return None
    coast = math.inf if rec.coast_until is None else float(rec.coast_until)
    return (x, y, r, vx, vy, float(rec.t_set), coast, rec.source == "scenario")


@dataclass(frozen=True)
class ObstacleIndex:
    """An immutable spatial index of the store as of ``version`` (positions at ``t_ref``)."""

    version: int
    t_ref: float
    records: tuple[ObstacleRecord, ...]       # indexed, in tree order
    tree: cKDTree | None                      # over their centres at t_ref
    reach: float                              # the largest indexed reach (m)
    speed: float                              # the largest indexed speed (m/s)
    always: tuple[ObstacleRecord, ...] = ()   # not indexed (huge, fast or not finite): scanned
    built_wall: float = field(default_factory=time.monotonic)


EMPTY_INDEX = ObstacleIndex(0, 0.0, (), None, 0.0, 0.0)


def build_index(entries: Iterable[tuple[ObstacleRecord, Geometry | None]], version: int,
                t_ref: float, scenario_shift: tuple[float, float]) -> ObstacleIndex:
    """The index of ``entries`` (record, its geometry); vectorised, and run in a worker thread
    (it touches nothing shared)."""
    pairs = list(entries)
    always = [rec for rec, g in pairs if g is None]
    good = [(rec, g) for rec, g in pairs if g is not None]
    if not good:
        return ObstacleIndex(version, t_ref, (), None, 0.0, 0.0, tuple(always))
    g = np.array([geom for _, geom in good], float)            # (M, 8)
    with np.errstate(all="ignore"):
        dt = np.maximum(0.0, np.minimum(t_ref, g[:, 6]) - g[:, 5])
        x = g[:, 0] + g[:, 3] * dt + np.where(g[:, 7] > 0, scenario_shift[0], 0.0)
        y = g[:, 1] + g[:, 4] * dt + np.where(g[:, 7] > 0, scenario_shift[1], 0.0)
        speed = np.hypot(g[:, 3], g[:, 4])
        ok = (np.isfinite(x) & np.isfinite(y) & np.isfinite(g[:, 2]) & np.isfinite(speed)
              & (g[:, 2] <= BIG_REACH_M) & (speed <= FAST_MPS))
    keep = np.flatnonzero(ok)
    always.extend(good[i][0] for i in np.flatnonzero(~ok))
    if not len(keep):
        return ObstacleIndex(version, t_ref, (), None, 0.0, 0.0, tuple(always))
    tree = cKDTree(np.column_stack([x[keep], y[keep]]))
    return ObstacleIndex(version, t_ref, tuple(good[i][0] for i in keep), tree,
                         float(g[keep, 2].max()), float(speed[keep].max()), tuple(always))


class ObstacleStore:
    """All known obstacles by id. ``now`` is the service clock (simulated seconds).

    Mutations happen on the event loop (API handlers, the runtime); each bumps ``version`` and
    is logged so that :meth:`near` can check what changed since the published index.
    """

    def __init__(self) -> None:
        self._items: dict[str, ObstacleRecord] = {}
        self._geometry: dict[str, Geometry | None] = {}
        self._ids = itertools.count(1)
        self.scenario_shift: tuple[float, float] = (0.0, 0.0)
        self.version = 0
        self._changes: dict[str, int] = {}      # id -> version of its last change
        self._lost: dict[int, str] = {}         # sysid -> id of its lost-vehicle obstacle
        self.index: ObstacleIndex = EMPTY_INDEX
        self.rebuilds = 0
        self.last_examined = 0                  # records checked exactly by the last near()
        self._changed = asyncio.Event()

    # ---- mutations ------------------------------------------------------------------------
    def _touch(self, obstacle_id: str) -> None:
        self.version += 1
        self._changes[obstacle_id] = self.version
        self._changed.set()

    def _store(self, rec: ObstacleRecord) -> None:
        self._items[rec.id] = rec
        self._geometry[rec.id] = geometry(rec)
        self._touch(rec.id)

    def _entries(self) -> list[tuple[ObstacleRecord, Geometry | None]]:
        return [(rec, self._geometry.get(key)) for key, rec in self._items.items()]

    def _remove(self, obstacle_id: str) -> ObstacleRecord | None:
        self._geometry.pop(obstacle_id, None)
        rec = self._items.pop(obstacle_id, None)
        if rec is not None:
            self._touch(obstacle_id)
        return rec

    def _shift(self, rec: ObstacleRecord) -> tuple[float, float]:
        return self.scenario_shift if rec.source == "scenario" else (0.0, 0.0)

    def load_scenario(self, obstacles: tuple[Cylinder | Prism, ...], t0: float = 0.0,
                      shift: tuple[float, float] = (0.0, 0.0)) -> None:
        """Replace the scenario obstacles; ``t0`` is the service time of the scenario's t = 0."""
        for key in [k for k, v in self._items.items() if v.source == "scenario"]:
            self._remove(key)
        self.scenario_shift = shift
        for obstacle in obstacles:
            self._store(replace(from_mpc(obstacle, "scenario"), t_set=t0))

    def list(self, now: float) -> list[ObstacleRecord]:
        return [rec.at(now, self._shift(rec)) for rec in self._items.values()]

    def __len__(self) -> int:
        return len(self._items)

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
        self._store(rec)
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
        self._store(validate(rec))
        return self.get(obstacle_id, now)

    def delete(self, obstacle_id: str) -> None:
        rec = self._remove(obstacle_id)
        if rec is None:
            raise ObstacleNotFound(f"no obstacle with id {obstacle_id!r}")
        if rec.sysid is not None:
            self._lost.pop(rec.sysid, None)

    def add_lost_vehicle(self, sysid: int, position: tuple[float, float, float],
                         velocity: tuple[float, float, float], radius: float, t_seen: float,
                         coast_s: float) -> ObstacleRecord:
        rec = lost_vehicle_record(sysid, position, velocity, radius, t_seen, coast_s)
        self._store(rec)
        self._lost[sysid] = rec.id
        return rec

    def remove_lost_vehicle(self, sysid: int) -> bool:
        self._lost.pop(sysid, None)
        return self._remove(f"lost-{sysid}") is not None

    def lost_sysids(self) -> set[int]:
        return set(self._lost)

    def count(self, source: ObstacleSource) -> int:
        """How many stored obstacles came from ``source`` (the API caps operator obstacles)."""
        return sum(1 for r in self._items.values() if r.source == source)

    # ---- the sensing query ----------------------------------------------------------------
    def near(self, now: float, positions: np.ndarray,
             range_m: float) -> builtins.list[ObstacleRecord]:  # here `list` is the method
        """Obstacles (at ``now``) whose surface is within ``range_m`` of any of ``positions``
        (N, 3), in 3D as :func:`service.mpc.clearance` measures it.

        Cost: the tree query plus an exact check of the candidates (``last_examined``), which
        are the obstacles near the positions, those changed since the index was built, and
        the few kept out of the tree. A malformed record raises here (the tick's supervision
        turns that into a safe fallback), it is not silently skipped.
        """
        pos = np.asarray(positions, float).reshape(-1, 3)
        pos = pos[np.all(np.isfinite(pos), axis=1)]
        if len(pos) == 0 or not self._items:
            self.last_examined = 0
            return []
        idx = self.index
        changed = {i for i, v in self._changes.items() if v > idx.version}
        candidates: list[ObstacleRecord] = []
        if idx.tree is not None:
            radius = range_m + idx.reach + idx.speed * abs(now - idx.t_ref)
            hits = idx.tree.query_ball_point(pos[:, :2], radius)
            found: set[int] = set()
            for h in hits:
                found.update(h)
            candidates.extend(r for r in (idx.records[i] for i in sorted(found))
                              if r.id not in changed)
        candidates.extend(r for r in idx.always if r.id not in changed)
        candidates.extend(self._items[i] for i in sorted(changed) if i in self._items)
        self.last_examined = len(candidates)
        out = []
        for rec in candidates:
            moved = rec.at(now, self._shift(rec))
            if float(np.min(clearance(moved.to_mpc(), pos))) <= range_m:
                out.append(moved)
        return out

    # ---- index maintenance ----------------------------------------------------------------
    def needs_rebuild(self, now: float) -> bool:
        idx = self.index
        if self.version != idx.version:
            return True
        return idx.speed * abs(now - idx.t_ref) > REBASE_M

    def publish(self, index: ObstacleIndex) -> bool:
        """Swap in ``index`` unless a newer one is already published; forget the changes it
        covers."""
        if index.version < self.index.version:
            return False
        self.index = index
        self.rebuilds += 1
        self._changes = {i: v for i, v in self._changes.items() if v > index.version}
        return True

    def rebuild(self, now: float) -> ObstacleIndex:
        """Build and publish the index here (start-up, tests); the service uses maintain()."""
        idx = build_index(self._entries(), self.version, now, self.scenario_shift)
        self.publish(idx)
        return idx

    async def maintain(self, now: Callable[[], float]) -> None:
        """Rebuild the index off the event loop after changes (at most every MIN_REBUILD_S)
        and when moving obstacles have gone far from where they were indexed."""
        while True:
            self._changed.clear()
            if not self.needs_rebuild(now()):
                # asyncio.timeout, not wait_for: 3.11's wait_for drops a cancel that lands with
                # the event, and this task is cancelled when the service stops.
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(MAINTAIN_CHECK_S):
                        await self._changed.wait()
                continue
            # A snapshot of the entries (cheap) is taken here; the records are immutable.
            entries, version, shift, t = (self._entries(), self.version, self.scenario_shift,
                                          now())
            index = await asyncio.to_thread(build_index, entries, version, t, shift)
            self.publish(index)
            await asyncio.sleep(MIN_REBUILD_S)


# ---- uncertainty of the vehicles' positions (issue 12: lossy, delayed links) -----------------
MITER_MIN = 0.25        # 1 + cos(turn) below this (corners sharper than ~100°): bevelled


def inflated(obstacle: Cylinder | Prism, by_m: float) -> Cylinder | Prism:
    """``obstacle`` grown by ``by_m`` all round (the solve's copy; what is stored and scored
    does not change): a cylinder's radius, a prism's edges pushed out along their normals
    (mitred corners, a superset of the true offset; very sharp ones bevelled) and either's
    vertical extent. Used to keep the plan clear of obstacles by the uncertainty of where a
    vehicle is when its last fix is old (``service.control.prediction.position_uncertainty_m``).
    """
    d = float(by_m)
    if not (math.isfinite(d) and d > 0.0):
        return obstacle
    z_min = obstacle.z_min - d if math.isfinite(obstacle.z_min) else obstacle.z_min
    z_max = obstacle.z_max + d if math.isfinite(obstacle.z_max) else obstacle.z_max
    if isinstance(obstacle, Cylinder):
        return replace(obstacle, radius=obstacle.radius + d, z_min=z_min, z_max=z_max)
    v = np.asarray(obstacle.vertices, float)           # counter-clockwise (Prism stores so)
    edges = np.roll(v, -1, axis=0) - v
    normals = np.column_stack([edges[:, 1], -edges[:, 0]])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    out: list[tuple[float, float]] = []
    for i in range(len(v)):
        n1, n2 = normals[i - 1], normals[i]             # the edges into and out of vertex i
        c = 1.0 + float(n1 @ n2)
        if c >= MITER_MIN:
            p = v[i] + d * (n1 + n2) / c
            out.append((float(p[0]), float(p[1])))
        else:
            for n in (n1, n2):
                p = v[i] + d * n
                out.append((float(p[0]), float(p[1])))
    return replace(obstacle, vertices=tuple(out), z_min=z_min, z_max=z_max)
