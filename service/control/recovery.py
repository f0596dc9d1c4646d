"""Keep the MPC problem well-posed when a drone is already too close to an obstacle.

The MPC core refuses to plan from a state within ``r_drone`` of an obstacle, and within
``r_drone + margin`` its avoidance constraints (Eq. 8-16) are violated from the first step
(the solve fails with relaxed constraints). Failing every tick would leave the fallback braking
the drone *where it is*, next to the obstacle, forever. Instead the offending
obstacle is shrunk, for this solve only, until the current state is just clear of it
(cylinder: smaller radius; prism: scaled about its centroid), so the plan's constraints push the
drone out rather than pin it. An obstacle that would have to shrink to nothing is left out.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from service.mpc import Cylinder, Prism, clearance

EPS_M = 0.1
MIN_RADIUS_M = 0.05


def _ok(obstacle: Cylinder | Prism, positions: np.ndarray, need: float) -> bool:
    return bool(np.all(np.asarray(clearance(obstacle, positions), float) >= need))


def recover_start(obstacles: list[Cylinder | Prism], positions: np.ndarray,
                  r_drone: float, margin: float = 0.0) -> tuple[list[Cylinder | Prism], list[str]]:
    """Obstacles adjusted so every drone starts at least ``r_drone + margin + EPS_M`` clear of
    them (the clearance the avoidance constraints ask for), when one is closer than
    ``r_drone`` (the core refuses) or than ``r_drone + margin`` (the constraints would be
    violated from the first step, and the solve fails with relaxed constraints)."""
    need = r_drone + margin + EPS_M
    out: list[Cylinder | Prism] = []
    notes: list[str] = []
    for obs in obstacles:
        if _ok(obs, positions, r_drone + margin):
            out.append(obs)
            continue
        fixed: Cylinder | Prism | None = None
        if isinstance(obs, Cylinder):
            d = np.hypot(positions[:, 0] - obs.center[0], positions[:, 1] - obs.center[1])
            radius = float(d.min()) - need
            if radius >= MIN_RADIUS_M:
                fixed = replace(obs, radius=radius)
        else:
            verts = np.asarray(obs.vertices, float)
            centroid = verts.mean(axis=0)
            scale = 1.0
            for _ in range(12):
                scale *= 0.75
                candidate = replace(obs, vertices=tuple(
                    (float(x), float(y)) for x, y in centroid + (verts - centroid) * scale))
                if _ok(candidate, positions, need):
                    fixed = candidate
                    break
        if fixed is None:
            notes.append(f"obstacle {obs.id} left out of this solve: a drone is inside it")
        else:
            out.append(fixed)
            notes.append(f"obstacle {obs.id} shrunk for this solve: a drone is within "
                         f"{r_drone + margin:.2f} m of it")
    return out, notes
