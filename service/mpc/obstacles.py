"""Obstacles: vertical cylinders and convex prisms, optionally z-bounded and moving (Section II-D).

Positions are fleet NED (z down): a bounded obstacle occupies z_min <= z <= z_max, so "above" it
means z < z_min. Moving obstacles keep a constant horizontal velocity; :func:`at_time` moves them.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import TypeGuard

import numpy as np

from .errors import ObstacleError

#: Tolerance (m) when deciding whether a prism's vertices are convex / collinear.
HULL_TOL = 1e-9


def _check_common(kind: str, oid: str, velocity: tuple[float, float], z_min: float,
                  z_max: float) -> tuple[float, float]:
    if not isinstance(oid, str) or not oid:
        raise ObstacleError(f"{kind} id must be a non-empty string, got {oid!r}")
    vel = tuple(float(v) for v in velocity)
    if len(vel) != 2 or not all(math.isfinite(v) for v in vel):
        raise ObstacleError(f"{kind} {oid!r}: velocity must be two finite numbers: {velocity!r}")
    if math.isnan(z_min) or math.isnan(z_max) or z_min >= z_max:
        raise ObstacleError(f"{kind} {oid!r}: need z_min < z_max, got {z_min} and {z_max}")
    return vel[0], vel[1]


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder of ``radius`` around ``center`` (x, y), infinite or z-bounded."""

    id: str
    center: tuple[float, float]
    radius: float
    velocity: tuple[float, float] = (0.0, 0.0)
    z_min: float = -math.inf
    z_max: float = math.inf

    def __post_init__(self) -> None:
        vel = _check_common("Cylinder", self.id, self.velocity, self.z_min, self.z_max)
        center = tuple(float(c) for c in self.center)
        if len(center) != 2 or not all(math.isfinite(c) for c in center):
            raise ObstacleError(f"Cylinder {self.id!r}: center must be (x, y), got {self.center!r}")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ObstacleError(f"Cylinder {self.id!r}: radius must be > 0, got {self.radius!r}")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "velocity", vel)
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "z_min", float(self.z_min))
        object.__setattr__(self, "z_max", float(self.z_max))


@dataclass(frozen=True)
class Prism:
    """Vertical prism over a convex polygon; vertices in any order (stored counter-clockwise)."""

    id: str
    vertices: tuple[tuple[float, float], ...]
    velocity: tuple[float, float] = (0.0, 0.0)
    z_min: float = -math.inf
    z_max: float = math.inf

    def __post_init__(self) -> None:
        vel = _check_common("Prism", self.id, self.velocity, self.z_min, self.z_max)
        try:
            pts = np.array(self.vertices, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ObstacleError(f"Prism {self.id!r}: vertices must be (x, y) pairs") from exc
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise ObstacleError(f"Prism {self.id!r}: vertices must be finite (x, y) pairs")
        hull = convex_hull(pts)
        if len(hull) < 3:
            raise ObstacleError(f"Prism {self.id!r}: vertices span no area (need 3 non-collinear)")
        on_boundary = _on_hull_boundary(pts, pts[hull])
        if not np.all(on_boundary):
            bad = pts[~on_boundary][0].tolist()
            raise ObstacleError(
                f"Prism {self.id!r} is not convex: vertex {bad} lies inside the hull of the others"
            )
        object.__setattr__(self, "vertices", tuple((float(x), float(y)) for x, y in pts[hull]))
        object.__setattr__(self, "velocity", vel)
        object.__setattr__(self, "z_min", float(self.z_min))
        object.__setattr__(self, "z_max", float(self.z_max))

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals (E, 2) and offsets (E,): inside means normals @ p <= offsets."""
        return self._edge_data

    @functools.cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray]:
        """Boundary segments a -> a + ab as (E, 2) starts and (E, 2) vectors (cached like
        ``_edge_data``)."""
        v = np.array(self.vertices)
        return v, np.roll(v, -1, axis=0) - v

    @functools.cached_property
    def _edge_data(self) -> tuple[np.ndarray, np.ndarray]:
        # Cached in the instance dict (allowed on a frozen dataclass); the obstacle is immutable.
        v = np.array(self.vertices)
        d = np.roll(v, -1, axis=0) - v
        normals = np.stack([d[:, 1], -d[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return normals, np.einsum("ea,ea->e", normals, v)


Obstacle = Cylinder | Prism


def convex_hull(points: np.ndarray) -> list[int]:
    """Indices of the convex hull, counter-clockwise, collinear points dropped (monotone chain)."""
    order = sorted(range(len(points)), key=lambda k: (points[k][0], points[k][1]))

    def cross(o: int, a: int, b: int) -> float:
        pa, pb, po = points[a], points[b], points[o]
        return float((pa[0] - po[0]) * (pb[1] - po[1]) - (pa[1] - po[1]) * (pb[0] - po[0]))

    lower: list[int] = []
    for k in order:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], k) <= HULL_TOL:
            lower.pop()
        lower.append(k)
    upper: list[int] = []
    for k in reversed(order):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], k) <= HULL_TOL:
            upper.pop()
        upper.append(k)
    hull = lower[:-1] + upper[:-1]
    # Drop duplicates of the same point.
    out: list[int] = []
    for k in hull:
        if not any(np.allclose(points[k], points[m]) for m in out):
            out.append(k)
    return out


def _on_hull_boundary(points: np.ndarray, hull: np.ndarray) -> np.ndarray:
    d = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([d[:, 1], -d[:, 0]], axis=1) / np.linalg.norm(d, axis=1)[:, None]
    gaps = np.einsum("ea,pa->pe", normals, points) - np.einsum("ea,ea->e", normals, hull)[None]
    return np.asarray(np.max(gaps, axis=1) >= -1e-7)


def unbounded_cylinder(obstacle: Obstacle) -> TypeGuard[Cylinder]:
    """Whether ``obstacle`` is a cylinder infinite in z: its clearance and half-spaces are the
    horizontal ones, which the batched paths compute for many at once."""
    return (isinstance(obstacle, Cylinder) and math.isinf(obstacle.z_min)
            and math.isinf(obstacle.z_max))


def at_time(obstacle: Obstacle, t: float) -> Obstacle:
    """The obstacle moved by velocity * t (t in seconds from now)."""
    vx, vy = obstacle.velocity
    if vx == 0.0 and vy == 0.0:
        return obstacle
    return translated(obstacle, (vx * t, vy * t, 0.0))


def translated(obstacle: Obstacle, shift: Sequence[float] | np.ndarray) -> Obstacle:
    """The obstacle moved by ``shift`` (3,) m: its footprint and its vertical extent."""
    dx, dy, dz = (float(v) for v in shift)
    if isinstance(obstacle, Cylinder):
        cx, cy = obstacle.center
        return replace(obstacle, center=(cx + dx, cy + dy), z_min=obstacle.z_min + dz,
                       z_max=obstacle.z_max + dz)
    return replace(obstacle, vertices=tuple((x + dx, y + dy) for x, y in obstacle.vertices),
                   z_min=obstacle.z_min + dz, z_max=obstacle.z_max + dz)


def to_segments(points: np.ndarray, starts: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Offsets (P, E, 2) from the closest point of each segment a -> a + ab (starts, vectors
    (E, 2)) to each point (P, 2): ``points[:, None] - closest``. The one closest-point-on-segment
    of the project; a degenerate segment (a point) is its start."""
    ap = points[:, None, :] - starts[None]
    ab2 = np.maximum(np.einsum("ea,ea->e", vectors, vectors), 1e-18)
    t = np.clip(np.einsum("pea,ea->pe", ap, vectors) / ab2, 0.0, 1.0)
    return np.asarray(ap - t[..., None] * vectors[None])


def horizontal_distance(obstacle: Obstacle, p: np.ndarray) -> np.ndarray:
    """Signed horizontal distance of points (..., >=2) to the footprint's boundary (< 0 inside)."""
    pts = np.asarray(p, dtype=float)[..., :2]
    if isinstance(obstacle, Cylinder):
        return np.asarray(np.linalg.norm(pts - np.array(obstacle.center), axis=-1)
                          - obstacle.radius)
    a, ab = obstacle._segments
    normals, offsets = obstacle.edges()
    flat = pts.reshape(-1, 2)
    gaps = flat @ normals.T - offsets[None]
    inside = np.max(gaps, axis=1)
    seg = np.linalg.norm(to_segments(flat, a, ab), axis=-1).min(axis=1)
    out = np.where(inside <= 0.0, inside, seg)
    return np.asarray(out.reshape(pts.shape[:-1]))


def clearance(obstacle: Obstacle, p: np.ndarray) -> np.ndarray:
    """Signed distance of points (..., 3) to the obstacle's surface, negative inside.

    For an infinite obstacle this is the horizontal distance; for a z-bounded one it is the 3D
    distance to the bounded solid (a point above or below it is clear by its vertical gap).
    """
    pts = np.asarray(p, dtype=float)
    h = horizontal_distance(obstacle, pts)
    if math.isinf(obstacle.z_min) and math.isinf(obstacle.z_max):
        return h
    z = pts[..., 2]
    v = np.maximum(obstacle.z_min - z, z - obstacle.z_max)
    outside = np.hypot(np.maximum(h, 0.0), np.maximum(v, 0.0))
    return np.asarray(np.where((h <= 0.0) & (v <= 0.0), np.maximum(h, v), outside))


def sensed(obstacles: Iterable[Obstacle], positions: np.ndarray,
           sensing_range: float) -> list[Obstacle]:
    """Obstacles whose surface is within ``sensing_range`` of at least one drone (no prior map)."""
    pos = np.asarray(positions, dtype=float).reshape(-1, 3)
    return [o for o in obstacles if float(np.min(clearance(o, pos))) <= sensing_range]


def separating_halfspaces(obstacle: Obstacle, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-spaces n^T x >= h (unit n, 3D) that keep the obstacle out and pass close to points p.

    For each point (P, 3) the normal points from the obstacle's closest point towards p (Eq. 15),
    and h = max over the obstacle's points w of n^T w (Eq. 16 with the opposite sign convention:
    a cylinder gives n^T c + R, a prism the max over its vertices). For z-bounded obstacles the
    horizontal top/bottom planes compete, and the one p is farthest beyond wins. Returns (P, 3)
    normals and (P,) offsets; n^T p - h is the point's signed distance to the plane.
    """
    pts = np.asarray(p, dtype=float).reshape(-1, 3)
    n_pts = pts.shape[0]
    normals = np.zeros((n_pts, 3))
    if isinstance(obstacle, Cylinder):
        c = np.array(obstacle.center)
        d = pts[:, :2] - c
        r = np.linalg.norm(d, axis=1)
        safe = r > 1e-9
        normals[safe, :2] = d[safe] / r[safe, None]
        normals[~safe, 0] = 1.0
        offsets = normals[:, :2] @ c + obstacle.radius
    else:
        v, ab = obstacle._segments
        en, eb = obstacle.edges()
        gaps = pts[:, :2] @ en.T - eb[None]
        inside = np.max(gaps, axis=1) <= 0.0
        # Closest point on the boundary for points outside.
        diff = to_segments(pts[:, :2], v, ab)
        dist = np.linalg.norm(diff, axis=-1)
        k = np.argmin(dist, axis=1)
        closest = diff[np.arange(n_pts), k]
        cd = dist[np.arange(n_pts), k]
        out_ok = (~inside) & (cd > 1e-9)
        normals[out_ok, :2] = closest[out_ok] / cd[out_ok, None]
        # Inside (or on the boundary): the face of least penetration.
        fallback = ~out_ok
        normals[fallback, :2] = en[np.argmax(gaps[fallback], axis=1)]
        offsets = np.max(normals[:, :2] @ v.T, axis=1)
    if not (math.isinf(obstacle.z_min) and math.isinf(obstacle.z_max)):
        sep = np.einsum("pa,pa->p", normals, pts) - offsets
        for nz, hz in ((-1.0, -obstacle.z_min), (1.0, obstacle.z_max)):
            if math.isinf(hz):
                continue
            sep_z = nz * pts[:, 2] - hz
            better = sep_z > sep
            normals[better] = np.array([0.0, 0.0, nz])
            offsets = np.where(better, hz, offsets)
            sep = np.where(better, sep_z, sep)
    return normals, offsets
