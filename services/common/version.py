"""The services' one version: the installed distribution's (``pyproject.toml``'s
``[project] version``), shown by every service's ``/healthz`` and OpenAPI schema."""

from __future__ import annotations

from importlib import metadata

DISTRIBUTION = "reflectvlm"  # [project] name in pyproject.toml
UNKNOWN_VERSION = "0.0.0+unknown"  # run from a checkout that was never installed


def installed_version(distribution: str = DISTRIBUTION) -> str:
    """The installed version of ``distribution``, or UNKNOWN_VERSION when it is not installed."""
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return UNKNOWN_VERSION


VERSION = installed_version()

__all__ = ["DISTRIBUTION", "UNKNOWN_VERSION", "VERSION", "installed_version"]
