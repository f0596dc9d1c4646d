"""Domain errors of the service; the API maps each base class to one HTTP status (api/errors.py)."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class of the service's domain errors."""


class InvalidField(ServiceError, ValueError):
    """A value supplied by the operator is invalid (HTTP 422); ``field`` is its dotted name."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class Conflict(ServiceError):
    """The request is valid but not now, in this state (HTTP 409); the message says why."""


class NotFound(ServiceError, KeyError):
    """No such resource (HTTP 404)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "not found"
