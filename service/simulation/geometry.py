"""Distances from points to obstacles, written independently of the MPC core so that the metrics
check the controller rather than share its code.

The definition matches ``service.mpc.clearance``: the signed *horizontal* distance from a point to
the obstacle's surface (negative inside), obstacles being vertical cylinders or convex prisms that
move with a constant horizontal velocity. Where an obstacle has a finite vertical extent
``[z_min, z_max]`` the distance is the 3D signed distance to the bounded solid (a point above or
below it is clear by its vertical gap).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["obstacle_clearance", "polygon_signed_distance"]


def _ccw(vertices: np.ndarray) -> np.ndarray:
    centre = vertices.mean(axis=0)
    angle = np.arctan2(vertices[:, 1] - centre[1], vertices[:, 0] - centre[0])
    return vertices[np.argsort(angle)]


def polygon_signed_distance(vertices: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Signed distance from points ``q`` (..., 2) to a convex polygon (any vertex order)."""
    v = _ccw(np.asarray(vertices, dtype=float))
    a, b = v, np.roll(v, -1, axis=0)  # edges a -> b, counter-clockwise
    e = b - a
    length = np.linalg.norm(e, axis=1)
    normal = np.stack([e[:, 1], -e[:, 0]], axis=1) / length[:, None]  # outward for CCW
    rel = q[..., None, :] - a  # (..., E, 2)
    side = np.einsum("...ej,ej->...e", rel, normal)
    inside = np.all(side <= 0.0, axis=-1)
    # Outside: exact distance to the nearest edge segment. Inside: distance to the nearest edge
    # line, which for a convex polygon is the distance to the boundary.
    s = np.clip(np.einsum("...ej,ej->...e", rel, e) / (length**2), 0.0, 1.0)
    nearest = a + s[..., None] * e
    d_edge = np.linalg.norm(q[..., None, :] - nearest, axis=-1).min(axis=-1)
    return np.where(inside, side.max(axis=-1), d_edge)


def obstacle_clearance(obstacle: Any, p: np.ndarray, t: np.ndarray | float = 0.0) -> np.ndarray:
    """Signed distance (...,) from points ``p`` (..., 3) at times ``t`` (broadcast) to ``obstacle``.

    ``obstacle`` is a ``service.mpc`` ``Cylinder`` (``center``, ``radius``) or ``Prism``
    (``vertices``), both with ``velocity``, ``z_min``, ``z_max``; its geometry is the one at t = 0,
    moved by ``velocity * t``.
    """
    p = np.asarray(p, dtype=float)
    t = np.asarray(t, dtype=float)
    q = p[..., :2] - np.asarray(obstacle.velocity, dtype=float) * t[..., None]
    if hasattr(obstacle, "radius"):
        horizontal = np.linalg.norm(q - np.asarray(obstacle.center, dtype=float), axis=-1)
        horizontal = horizontal - obstacle.radius
    else:
        horizontal = polygon_signed_distance(np.asarray(obstacle.vertices, dtype=float), q)
    if np.isinf(obstacle.z_min) and np.isinf(obstacle.z_max):
        return horizontal
    z = p[..., 2]
    vertical = np.maximum(obstacle.z_min - z, z - obstacle.z_max)  # signed, < 0 within the band
    outside = np.hypot(np.maximum(horizontal, 0.0), np.maximum(vertical, 0.0))
    inside = (horizontal <= 0.0) & (vertical <= 0.0)
    return np.where(inside, np.maximum(horizontal, vertical), outside)
