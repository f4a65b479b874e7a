"""The service's own version, as installed: /openapi.json's info.version and ``lognn_build_info``."""

from __future__ import annotations

from importlib import metadata

DISTRIBUTION = "lognn-service"


def package_version() -> str:
    """The installed distribution's version; a source tree that was never installed says so."""
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "0+unknown"
