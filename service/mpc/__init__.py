"""Pure MPC core of formation-gcs: collision-free formation flight (numpy in, dataclass out).

Implements the paper "Online Collision-free Formation Flight under Dynamic and Static Obstacles":
the fleet model (Eq. 1), virtual-reference and consensus formations (Eq. 2-3, 6-7), the MPC of
Eq. 5 with a dual-mode LQR/Lyapunov terminal cost (Eq. 17-18) and four avoidance methods
(Eq. 8-16).
"""

from .avoidance import AVOIDANCE_METHODS, AvoidanceMethod, get_method
from .config import AvoidanceParams, Limits, MPCConfig, Weights
from .controller import FormationMPC
from .errors import ConfigError, FormationError, MPCError, ObstacleError
from .fallback import braking_input, shifted_plan
from .formation import FormationSpec, desired_states, laplacian, rotation_from_velocity
from .model import double_integrator, fleet_matrices
from .obstacles import Cylinder, Obstacle, Prism, at_time, clearance, sensed
from .result import MPCResult
from .terminal import lyapunov_terminal

__all__ = [
    "AVOIDANCE_METHODS",
    "AvoidanceMethod",
    "AvoidanceParams",
    "ConfigError",
    "Cylinder",
    "FormationError",
    "FormationMPC",
    "FormationSpec",
    "Limits",
    "MPCConfig",
    "MPCError",
    "MPCResult",
    "Obstacle",
    "ObstacleError",
    "Prism",
    "Weights",
    "at_time",
    "braking_input",
    "clearance",
    "desired_states",
    "double_integrator",
    "fleet_matrices",
    "get_method",
    "laplacian",
    "lyapunov_terminal",
    "rotation_from_velocity",
    "sensed",
    "shifted_plan",
]
