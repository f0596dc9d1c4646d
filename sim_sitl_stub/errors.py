"""Errors raised by the stub vehicles: one base class, subclasses naming what was wrong."""


class StubError(Exception):
    """Base class of every error this package raises."""


class StubConfigError(StubError, ValueError):
    """A StubConfig field, a CLI option or a fleet argument has an invalid value."""
