"""Offline closed-loop simulation: plant, continuous-time metrics and ``simulate()``."""

from .closed_loop import Controller, SimulationResult, simulate
from .metrics import METRIC_KEYS, clearance_report, fleet_metrics, separation_report
from .plant import Plant, PlantConfig, Trajectory

__all__ = [
    "METRIC_KEYS",
    "Controller",
    "Plant",
    "PlantConfig",
    "SimulationResult",
    "Trajectory",
    "clearance_report",
    "fleet_metrics",
    "separation_report",
    "simulate",
]
