"""The versions a result depends on, written beside every run and into every MCAP record."""

from __future__ import annotations

import platform
import sys
from importlib import metadata

_PACKAGES = ("kth", "numpy", "torch", "eclipse-zenoh", "msgpack", "mcap", "pettingzoo", "gymnasium", "pyarrow", "scipy")


def versions() -> dict[str, str]:
    """Python, platform and package versions, as strings (MCAP metadata values must be).

    ``learner_kernel`` is the learner step in use (the compiled kernel or the torch path, see
    agent_node/kernel.py).
    """
    from agent_node.kernel import PATH

    out = {"python": sys.version.split()[0], "platform": platform.platform(), "learner_kernel": PATH}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
