"""The separation each drone pair must keep this tick: 2 R_drone + margin, grown by how far the
two drones may be off their predicted start (their position uncertainty, summed: either may be
off toward the other), the sum capped.

A per-tick parameter of the built problem, like an obstacle: the QP methods put it in the pair
half-space offsets, the NLP methods take it as a CasADi parameter, so a change never rebuilds.
"""

from __future__ import annotations

import numpy as np

from .config import AvoidanceParams
from .errors import ConfigError

#: Largest growth of one pair's separation (m): two fixes at their uncertainty cap (0.3 m each
#: in the service) ask 0.6 m; 0.5 m keeps a formation spaced 2 m feasible with room to spare.
PAIR_GROW_MAX_M = 0.5


def checked_pair_grow(grow: np.ndarray | None, n: int) -> np.ndarray:
    """``grow`` (N,) as a float array (zeros when None); ConfigError naming the field."""
    if grow is None:
        return np.zeros(n)
    arr = np.asarray(grow, dtype=float)
    if arr.shape != (n,):
        raise ConfigError(f"pair_grow must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ConfigError(f"pair_grow must be finite and >= 0, got {arr.tolist()}")
    return arr


def pair_growth(grow: np.ndarray, pi: np.ndarray, pj: np.ndarray) -> np.ndarray:
    """How much farther than 2 R_drone + margin the pairs (pi[p], pj[p]) must stay apart."""
    if not len(grow):
        return np.zeros(len(pi))
    return np.asarray(np.minimum(grow[pi] + grow[pj], PAIR_GROW_MAX_M))


def pair_separation(ap: AvoidanceParams, grow: np.ndarray, pi: np.ndarray,
                    pj: np.ndarray) -> np.ndarray:
    """Centre distance each pair (pi[p], pj[p]) must keep: 2 R_drone + margin + its growth."""
    return 2.0 * ap.r_drone + ap.margin + pair_growth(grow, pi, pj)
