"""Keep the MPC problem well-posed when a drone is already too close to an obstacle.

The MPC core refuses to plan from a state within ``r_drone`` of an obstacle, and within
``r_drone + margin`` its avoidance constraints (Eq. 8-16) are violated from the first step
(the solve fails with relaxed constraints). Failing every tick would leave the fallback braking
the drone *where it is*, next to the obstacle, forever; leaving the obstacle out would let the
plan fly straight into it. Instead, for this solve only, the obstacle is replaced by the part
of it that lies behind the drone, cut so that the drone is just clear of what remains:

* prism: the polygon clipped by the half-plane ``n . (x - p) <= -need``, where ``n`` is the
  direction from the nearest point of the obstacle to the drone ``p`` (inside: towards the
  nearest way out);
* cylinder: the circle inside the original one that touches it at the point farthest from the
  drone and whose surface is ``need`` from the drone.

Either way the replacement is a subset of the original obstacle and the constraint's normal
points the drone out along the shortest way. The caller passes last tick's cuts back in: a
static obstacle's cut is kept while it still leaves the drones clear, so a plan pressing inwards
meets the same face every tick rather than one re-cut ``EPS_M`` deeper each time (only tracking
error, the drone ending a tick closer than the plan said, lets it gain). With several drones
too close, the cuts are applied one after the other (each result is a subset of the last, so
earlier drones stay clear). Only an obstacle with nothing left behind the drone (smaller than
the clearance itself) is left out.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np

from service.mpc import Cylinder, Prism, clearance
from service.mpc.obstacles import to_segments

EPS_M = 0.05           # the recovered obstacle keeps the drone this much beyond r_drone + margin
MIN_RADIUS_M = 0.05
MIN_AREA_M2 = 1e-4

Obstacle = Cylinder | Prism


def _ok(obstacle: Obstacle, positions: np.ndarray, need: float) -> bool:
    return bool(np.all(np.asarray(clearance(obstacle, positions), float) >= need))


def _cut_cylinder(obs: Cylinder, p: np.ndarray, need: float) -> Cylinder | None:
    c = np.asarray(obs.center, float)
    d_vec = p[:2] - c
    d = float(np.hypot(*d_vec))
    u = d_vec / d if d > 1e-9 else np.array([1.0, 0.0])
    radius = 0.5 * (d + obs.radius - need)
    if radius < MIN_RADIUS_M:
        return None
    centre = c - (obs.radius - radius) * u
    return replace(obs, center=(float(centre[0]), float(centre[1])), radius=float(radius))


def _nearest_on_polygon(verts: np.ndarray, p: np.ndarray) -> np.ndarray:
    d = to_segments(p[None], verts, np.roll(verts, -1, axis=0) - verts)[0]
    return np.asarray(p - d[int(np.argmin(np.linalg.norm(d, axis=1)))])


def _clip_halfplane(verts: np.ndarray, n: np.ndarray, offset: float) -> np.ndarray:
    """Sutherland-Hodgman against one half-plane ``n . x <= offset``."""
    out: list[np.ndarray] = []
    m = len(verts)
    for i in range(m):
        a, b = verts[i], verts[(i + 1) % m]
        fa, fb = float(n @ a - offset), float(n @ b - offset)
        if fa <= 0.0:
            out.append(a)
        if (fa < 0.0 < fb) or (fb < 0.0 < fa):
            out.append(a + (b - a) * (fa / (fa - fb)))
    return np.array(out) if out else np.zeros((0, 2))


def _area(verts: np.ndarray) -> float:
    if len(verts) < 3:
        return 0.0
    x, y = verts[:, 0], verts[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _cut_prism(obs: Prism, p: np.ndarray, need: float) -> Prism | None:
    verts = np.asarray(obs.vertices, float)
    q = _nearest_on_polygon(verts, p[:2])
    inside = float(np.asarray(clearance(obs, p[None, :]), float)[0]) < 0.0
    diff = (q - p[:2]) if inside else (p[:2] - q)
    norm = float(np.hypot(*diff))
    if norm < 1e-9:   # on the boundary: away from the centroid
        diff = p[:2] - verts.mean(axis=0)
        norm = float(np.hypot(*diff))
        if norm < 1e-9:
            diff, norm = np.array([1.0, 0.0]), 1.0
    n = diff / norm
    clipped = _clip_halfplane(verts, n, float(n @ p[:2]) - need)
    if _area(clipped) < MIN_AREA_M2:
        return None
    try:
        return replace(obs, vertices=tuple((float(x), float(y)) for x, y in clipped))
    except ValueError:
        return None


def _size(obs: Obstacle) -> float:
    if isinstance(obs, Cylinder):
        return float(np.pi * obs.radius ** 2)
    return _area(np.asarray(obs.vertices, float))


def _static(obs: Obstacle) -> bool:
    return obs.velocity[0] == 0.0 and obs.velocity[1] == 0.0


def _within(inner: Obstacle, outer: Obstacle, tol: float = 1e-6) -> bool:
    """``inner`` lies inside ``outer`` (so a kept cut is still part of an obstacle that may
    have been moved through the API since)."""
    if isinstance(inner, Cylinder) and isinstance(outer, Cylinder):
        d = float(np.hypot(inner.center[0] - outer.center[0], inner.center[1] - outer.center[1]))
        return d + inner.radius <= outer.radius + tol
    if isinstance(inner, Prism) and isinstance(outer, Prism):
        pts = np.asarray(inner.vertices, float)
        pts3 = np.column_stack([pts, np.zeros(len(pts))])
        return bool(np.all(np.asarray(clearance(outer, pts3), float) <= tol))
    return False


def recover_start(obstacles: list[Obstacle], positions: np.ndarray,
                  r_drone: float, margin: float = 0.0,
                  previous: Mapping[str, Obstacle] | None = None,
                  cuts: dict[str, Obstacle] | None = None,
                  clearances: np.ndarray | None = None,
                  ) -> tuple[list[Obstacle], list[str]]:
    """Obstacles adjusted so every drone starts at least ``r_drone + margin + EPS_M`` clear of
    them, for those some drone is closer to than ``r_drone + margin`` (see the module
    docstring). Returns the obstacles for the solve and one note per obstacle changed.

    ``previous``: the cuts used last tick, by obstacle id. A static obstacle's previous cut is
    kept while it still leaves every drone ``r_drone + margin`` clear and is larger than a fresh
    one: a plan pressing inwards then meets the same face every tick instead of one re-cut
    ``EPS_M`` deeper each time, and the cut grows back as the drone moves away. ``cuts`` (if
    given) receives this tick's cuts, to pass as ``previous`` next tick. ``clearances`` (N, M):
    each drone's clearance to each obstacle when the caller has it already (sensing did)."""
    limit = r_drone + margin
    need = limit + EPS_M
    positions = np.asarray(positions, float)
    out: list[Obstacle] = []
    notes: list[str] = []
    for m, obs in enumerate(obstacles):
        c0 = (np.asarray(clearance(obs, positions), float) if clearances is None
              else clearances[:, m])
        if bool(np.all(c0 >= limit)):
            out.append(obs)
            continue
        fixed: Obstacle | None = obs
        for i in np.argsort(c0):
            if fixed is None:
                break
            if float(np.asarray(clearance(fixed, positions[i][None, :]), float)[0]) >= need:
                continue
            fixed = (_cut_cylinder(fixed, positions[i], need) if isinstance(fixed, Cylinder)
                     else _cut_prism(fixed, positions[i], need))
        if fixed is not None and not _ok(fixed, positions, limit):
            fixed = None
        kept = (previous or {}).get(obs.id)
        held = (kept is not None and _static(obs) and _within(kept, obs)
                and _ok(kept, positions, limit)
                and (fixed is None or _size(kept) > _size(fixed)))
        if held:
            fixed = kept
        worst = float(c0.min())
        where = "inside it" if worst < 0.0 else f"{worst:.2f} m from it"
        if fixed is None:
            notes.append(f"obstacle {obs.id} left out of this solve: a drone is {where} and "
                         f"nothing of it is left behind the drone")
            continue
        out.append(fixed)
        if cuts is not None:
            cuts[obs.id] = fixed
        notes.append(f"obstacle {obs.id} {'kept' if held else 'cut'} back for this solve: a "
                     f"drone is {where} (< {limit:.2f} m); the plan pushes it out")
    return out, notes
