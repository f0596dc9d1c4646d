"""Errors raised by the MAVLink bridge; every one derives from :class:`BridgeError`."""

from __future__ import annotations


class BridgeError(Exception):
    """Base class of every error the bridge raises."""


class LinkURLError(BridgeError, ValueError):
    """A link URL that cannot be used; the message names the bad part."""


class LinkError(BridgeError, OSError):
    """A transport that could not be opened or failed while running."""


class UnknownVehicleError(BridgeError, KeyError):
    """A system id that no link has seen a heartbeat from."""


class TlogError(BridgeError, ValueError):
    """A .tlog that cannot be read at all (missing, empty header)."""


class TlogDamaged(UserWarning):
    """Warning category: a .tlog was read only up to a damaged or truncated record."""
