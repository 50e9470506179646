"""One node's checkpoint files, the same code for every node: ``DIR/ep<E>/<node>.npz`` (layout: ``run_files``).

A checkpoint is a flat dict of numpy arrays and plain values (ints, strings: stored as 0-d arrays), written as one
``.npz`` via a temporary file, fsync and rename, after which the node's files older than its last two generations
are deleted. It is read with ``allow_pickle=False``: nothing in it runs code on load.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol.run_files import CHECKPOINT_EXT, node_file, prune, write_atomic


class Checkpoints:
    """Save and load the checkpoints of node ``node`` under ``root``."""

    def __init__(self, root: Path, node: str, log: logging.Logger) -> None:
        self.root, self.node, self.log = root, node, log

    def save(self, episodes_done: int, state: dict[str, Any]) -> Path:
        """Write ``state``, the node's state after ``episodes_done`` episodes; prune older generations."""
        path = node_file(self.root, episodes_done, self.node, CHECKPOINT_EXT)
        write_atomic(path, lambda tmp: _write(tmp, state))
        prune(self.root, self.node, CHECKPOINT_EXT)
        self.log.info("checkpoint after episode %d: %s", episodes_done - 1, path)
        return path

    def load(self, episodes_done: int, expect: dict[str, Any], restore: Callable[[dict[str, Any]], None]) -> None:
        """Hand ``restore`` the state saved after ``episodes_done`` episodes, whose entries ``expect`` names hold
        those values. ValueError ("cannot resume from <path>: ...") for a missing, unreadable or foreign file, or
        one that ``restore`` refuses (with a KeyError, ValueError or RuntimeError)."""
        path = node_file(self.root, episodes_done, self.node, CHECKPOINT_EXT)
        try:
            state = _read(path)
            held = {k: state[k] for k in expect}
            if any(np.asarray(held[k]).tolist() != v for k, v in expect.items()):
                raise ValueError("it holds " + ", ".join(f"{k} {np.asarray(v).tolist()}" for k, v in held.items())
                                 + "; expected " + ", ".join(f"{k} {v}" for k, v in expect.items()))
            restore(state)
        except (OSError, KeyError, ValueError, RuntimeError) as exc:
            raise ValueError(f"cannot resume from {path}: {exc}") from None
        self.log.info("resuming at episode %d from %s", episodes_done, path)


def _write(tmp: Path, state: dict[str, Any]) -> None:
    with open(tmp, "wb") as f:  # a file object: np.savez would add ".npz" to a name
        np.savez(f, **state)


def _read(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
