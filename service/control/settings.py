"""Controller settings changed at run time (PUT /api/controller), applied at the next tick.

Updates are partial: nested groups (weights, limits, avoidance_params) merge field by field and
the result is validated by the MPC config's own checks, so an invalid value is refused before it
can reach a solve. ``dt`` follows the tick rate and cannot be changed here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, fields, replace
from typing import Any

from service.errors import InvalidField
from service.mpc import AVOIDANCE_METHODS, ConfigError, MPCConfig

_GROUPS = ("weights", "limits", "avoidance_params")
_TOP = ("formation", "avoidance", "horizon", "control_horizon", "max_iter", "nlp_hessian")


class SettingsError(InvalidField):
    """An update was refused; ``field`` is the dotted name of the offending field."""


class ControllerSettings:
    def __init__(self, config: MPCConfig, tick_hz: float, delay_compensation: bool = True,
                 state_estimation: bool = True) -> None:
        self.tick_hz = tick_hz
        # Predict each fix over its link delay before solving (service.control.prediction).
        self.delay_compensation = delay_compensation
        # Estimate each velocity from the fixes' motion (service.control.estimation).
        self.state_estimation = state_estimation
        self._config = replace(config, dt=1.0 / tick_hz)
        self.version = 0

    @property
    def config(self) -> MPCConfig:
        return self._config

    def update(self, changes: Mapping[str, Any]) -> MPCConfig:
        cfg = self._config
        top: dict[str, Any] = {}
        switches = {"delay_compensation": self.delay_compensation,
                    "state_estimation": self.state_estimation}
        for key, value in changes.items():
            if value is None:
                continue
            if key in switches:
                if not isinstance(value, bool):
                    raise SettingsError(key, f"must be true or false, got {value!r}")
                switches[key] = value
            elif key in _GROUPS:
                group = getattr(cfg, key)
                known = {f.name for f in fields(group)}
                for sub in value:
                    if sub not in known:
                        raise SettingsError(f"{key}.{sub}", "unknown field")
                try:
                    top[key] = replace(group, **{k: v for k, v in value.items() if v is not None})
                except (ConfigError, ValueError, TypeError) as exc:
                    raise SettingsError(key, str(exc)) from exc
            elif key in _TOP:
                top[key] = value
            elif key in ("dt", "tick_hz", "methods"):
                raise SettingsError(key, "read-only")
            else:
                raise SettingsError(key, "unknown field")
        if "avoidance" in top and top["avoidance"] not in AVOIDANCE_METHODS:
            raise SettingsError("avoidance", f"{top['avoidance']!r} is not one of "
                                f"{', '.join(AVOIDANCE_METHODS)}")
        try:
            new = replace(cfg, **top)
        except (ConfigError, ValueError, TypeError) as exc:
            name = next((k for k in top if k in str(exc)), next(iter(top), "controller"))
            raise SettingsError(name, str(exc)) from exc
        self._config = new
        self.delay_compensation = switches["delay_compensation"]
        self.state_estimation = switches["state_estimation"]
        self.version += 1
        return new

    def as_dict(self) -> dict[str, Any]:
        cfg = self._config
        lim = asdict(cfg.limits)
        return {
            "formation": cfg.formation, "avoidance": cfg.avoidance, "horizon": cfg.horizon,
            "control_horizon": cfg.control_horizon, "dt": cfg.dt, "tick_hz": self.tick_hz,
            "max_iter": cfg.max_iter,
            "nlp_hessian": cfg.nlp_hessian,
            "weights": asdict(cfg.weights),
            "limits": {"a_max": lim["a_max"], "v_max": lim["v_max"],
                       "jerk_max": lim["jerk_max"]},
            # Strict JSON: a disabled bound (inf, e.g. trust_region) is reported as null.
            "avoidance_params": {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                                 for k, v in asdict(cfg.avoidance_params).items()},
            "methods": list(AVOIDANCE_METHODS),
            "delay_compensation": self.delay_compensation,
            "state_estimation": self.state_estimation,
        }
