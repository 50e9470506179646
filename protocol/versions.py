"""The versions a result depends on, written beside every run and into every MCAP record."""

from __future__ import annotations

import platform
import sys
from importlib import metadata

_PACKAGES = ("kth", "numpy", "torch", "eclipse-zenoh", "msgpack", "mcap", "pettingzoo", "gymnasium", "pyarrow", "scipy")


def versions() -> dict[str, str]:
    """Python, platform and package versions, as strings (MCAP metadata values must be)."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
