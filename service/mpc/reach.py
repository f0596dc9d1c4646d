"""Sparsity: which drone pairs and (drone, obstacle) combinations can matter within the horizon.

Under the Eq. 5 bounds a drone moves at most
    reach_i = min(sqrt(3) v_max T, |v_i| T + sqrt(3) a_max T^2 / 2),  T = K dt,
during the horizon (per-axis bounds, hence sqrt(3)). A pair enters the problem only when its
distance now is below reach_i + reach_j + 2 R_drone + margin, a (drone, obstacle) combination only
when the clearance now is below reach_i + |v_o| T + R_drone + margin. Anything else cannot come
into contact before the horizon ends, so leaving it out loses nothing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .config import MPCConfig
from .obstacles import Obstacle, clearance


def reach_distances(x0: np.ndarray, config: MPCConfig) -> np.ndarray:
    t = config.horizon * config.dt
    lim = config.limits
    speed = np.linalg.norm(x0[:, 3:6], axis=1)
    root3 = math.sqrt(3.0)
    return np.asarray(np.minimum(root3 * lim.v_max * t,
                                 speed * t + 0.5 * root3 * lim.a_max * t * t))


def reachable_pairs(x0: np.ndarray, config: MPCConfig,
                    grow: np.ndarray | None = None) -> tuple[tuple[int, int], ...]:
    n = x0.shape[0]
    if n < 2:
        return ()
    ap = config.avoidance_params
    reach = reach_distances(x0, config)
    pos = x0[:, :3]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    limit = reach[:, None] + reach[None] + 2.0 * ap.r_drone + ap.margin
    if grow is not None and len(grow):
        limit = limit + grow[:, None] + grow[None]      # the pair's grown separation
    i, j = np.nonzero(np.triu(dist < limit, k=1))
    return tuple((int(a), int(b)) for a, b in zip(i, j, strict=True))


def reachable_obstacles(x0: np.ndarray, obstacles: Sequence[Obstacle],
                        config: MPCConfig, *,
                        clearances: np.ndarray | None = None) -> tuple[tuple[int, int], ...]:
    """(drone, obstacle index) combinations, sorted by drone then obstacle. ``clearances``
    (N, M), when given, is ``clearance(obstacle m, x0[:, :3])`` already computed."""
    if not obstacles:
        return ()
    ap = config.avoidance_params
    t = config.horizon * config.dt
    reach = reach_distances(x0, config)
    out = []
    cl = (np.stack([clearance(o, x0[:, :3]) for o in obstacles], axis=1)  # (N, M)
          if clearances is None else clearances)
    ospeed = np.array([math.hypot(*o.velocity) for o in obstacles])
    limit = reach[:, None] + ospeed[None] * t + ap.r_drone + ap.margin
    for i, o in zip(*np.nonzero(cl < limit), strict=True):
        out.append((int(i), int(o)))
    return tuple(out)
