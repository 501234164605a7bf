"""vsplan.server -- the HTTP service (``app``), its settings and the ``vsplan`` CLI."""

from functools import cache
from importlib.metadata import PackageNotFoundError, version


@cache
def package_version() -> str:
    """The installed distribution's version (``0+unknown`` in an uninstalled tree); read
    once (parsing the metadata was most of what ``GET /health`` cost)."""
    try:
        return version("vsplan")
    except PackageNotFoundError:
        return "0+unknown"
