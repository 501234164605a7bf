"""vsplan.server -- the HTTP service (``app``), its settings and the ``vsplan`` CLI."""

from importlib.metadata import PackageNotFoundError, version


def package_version() -> str:
    """The installed distribution's version (``0+unknown`` in an uninstalled tree)."""
    try:
        return version("vsplan")
    except PackageNotFoundError:
        return "0+unknown"
