"""Errors raised by the MPC core. A failed solve is no error: it is a result, success=False."""


class MPCError(Exception):
    """Base class of every error the MPC core raises."""


class ConfigError(MPCError, ValueError):
    """A configuration value (or a model / array handed to the core) is invalid; names it."""


class FormationError(ConfigError):
    """The formation specification is inconsistent (offsets, graph or relative offsets D)."""


class ObstacleError(MPCError, ValueError):
    """An obstacle is malformed (e.g. a non-convex prism) or a drone starts inside one."""
