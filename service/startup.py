"""What is read once from the config before anything starts: the scenario (parsed at the edge
and handed to the Runtime), the controller settings it starts with, and the MAVLink signing key
(errors name the config key)."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

from service.config import ServiceConfig
from service.control.settings import ControllerSettings
from service.mpc import MPCConfig

if TYPE_CHECKING:
    from service.scenario import Scenario


def scenario_overrides(config: ServiceConfig) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if config.avoidance:
        out["avoidance"] = config.avoidance
    if config.formation:
        out["formation"] = config.formation
    return out


def configured_scenario(config: ServiceConfig) -> Scenario | None:
    """``config.scenario`` (a name or a file) parsed with the config's avoidance and formation,
    None without one: done once, at the edge (serve, replay, service.testing), and handed to
    the Runtime."""
    if not config.scenario:
        return None
    from service.scenario import load_scenario

    return load_scenario(config.scenario, **scenario_overrides(config))


def signing_key(config: ServiceConfig) -> bytes | None:
    """The key of ``signing_key_file``, read once at start-up (errors name the config key)."""
    if config.signing_key_file is None:
        return None
    from mavlink_bridge.signing import SigningKeyError, read_signing_key
    from service.config import ServiceConfigError

    try:
        return read_signing_key(config.signing_key_file)
    except SigningKeyError as exc:
        raise ServiceConfigError("signing_key_file", str(config.signing_key_file),
                                 str(exc)) from None


def controller_settings(config: ServiceConfig, scenario: Scenario | None) -> ControllerSettings:
    """The scenario's MPC settings (with the config's avoidance/formation), else the defaults."""
    mpc = scenario.mpc if scenario else MPCConfig()
    if not scenario and (config.avoidance or config.formation):
        mpc = replace(mpc, **scenario_overrides(config))
    return ControllerSettings(mpc, config.tick_hz, delay_compensation=config.delay_compensation,
                              state_estimation=config.state_estimation)
