"""Distributed formation MPC: one QP per vehicle, separated by buffered-Voronoi half-spaces.

See docs/distributed.md. Pure like the rest of :mod:`service.mpc` (arrays in, MPCResult out).
"""

from .agent import Agent, AgentPlan, AgentTick
from .controller import AgentBuilder, DistributedMPC
from .corridor import (
    cell_neighbours,
    neighbour_pairs,
    neighbour_radius,
    pair_halfspaces,
    required_separation,
)
from .engine import ENGINES, Engine, LocalEngine, make_engine

__all__ = [
    "ENGINES",
    "Agent",
    "AgentBuilder",
    "AgentPlan",
    "AgentTick",
    "DistributedMPC",
    "Engine",
    "LocalEngine",
    "cell_neighbours",
    "make_engine",
    "neighbour_pairs",
    "neighbour_radius",
    "pair_halfspaces",
    "required_separation",
]
