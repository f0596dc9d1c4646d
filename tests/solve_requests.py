"""Solve requests the solver-worker tests share: a square of four drones at rest, asked to
move 2 m north over the horizon."""

from __future__ import annotations

import numpy as np

from service.control.solver import SolveRequest
from service.mpc import FormationSpec, MPCConfig

SQUARE = np.array([[1.5, 1.5, 0.0], [1.5, -1.5, 0.0], [-1.5, -1.5, 0.0], [-1.5, 1.5, 0.0]])


def request(offsets: np.ndarray, cfg: MPCConfig) -> SolveRequest:
    """A request for vehicles 1-4 flying ``offsets`` from rest at the square's corners."""
    x0 = np.zeros((4, 6))
    x0[:, :3] = SQUARE
    ref_pos = np.zeros((cfg.horizon + 1, 3))
    ref_pos[:, 0] = np.linspace(0.0, 2.0, cfg.horizon + 1)
    ref_vel = np.tile([1.0, 0.0, 0.0], (cfg.horizon + 1, 1))
    return SolveRequest((cfg, (1, 2, 3, 4), offsets.tobytes()), cfg, FormationSpec(offsets=offsets),
                        x0, np.zeros((4, 3)), ref_pos, ref_vel, (), None)
