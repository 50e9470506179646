"""The versions a result depends on, written beside every run and into every MCAP record."""

from __future__ import annotations

import functools
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

_PACKAGES = ("kth", "numpy", "torch", "eclipse-zenoh", "msgpack", "mcap", "pettingzoo", "gymnasium", "pyarrow", "scipy")


def versions() -> dict[str, str]:
    """Python, platform and package versions, as strings (MCAP metadata values must be).

    ``learner_kernel`` is the learner step in use (the compiled kernel or the torch path, see
    agent_node/kernel.py); ``kth_commit`` the code's git commit (see :func:`code_commit`).
    """
    from agent_node.kernel import PATH

    out = {"python": sys.version.split()[0], "platform": platform.platform(), "learner_kernel": PATH,
           "kth_commit": code_commit()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@functools.lru_cache(maxsize=1)
def code_commit() -> str:
    """The git commit of the checkout this code runs from, ``+dirty`` if tracked files differ from it.

    ``unknown`` when the code is not a git checkout (an installed wheel) or git is missing.
    """
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")
