"""Offline closed-loop simulation: plant, continuous-time metrics and ``simulate()``."""

from .closed_loop import CONTROLLERS, Controller, SimulationResult, make_controller, simulate
from .metrics import METRIC_KEYS, clearance_report, fleet_metrics, separation_report
from .plant import Plant, PlantConfig, Trajectory

__all__ = [
    "CONTROLLERS",
    "METRIC_KEYS",
    "Controller",
    "Plant",
    "PlantConfig",
    "SimulationResult",
    "Trajectory",
    "clearance_report",
    "fleet_metrics",
    "make_controller",
    "separation_report",
    "simulate",
]
