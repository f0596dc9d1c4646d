"""formation-gcs: the ground-station service (control loop, API, CLI) and the MPC core."""

def _version() -> str:
    """The installed distribution's version; a source checkout that is not installed says so."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("formation-gcs")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()
