"""One node's checkpoint files, the same code for every node: ``DIR/ep<E>/<node>.<ext>`` (layout: ``run_files``).

A checkpoint is a flat dict of plain values and arrays, written via a temporary file, fsync and rename, after which
the node's files older than its last two generations are deleted. Two formats, by extension, neither of which runs
code on load: ``pt`` (agents: ``torch.save`` of tensors and plain values, read with ``weights_only=True``) and
``npz`` (the env server: numpy arrays, read with ``allow_pickle=False``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol.run_files import node_file, prune, write_atomic


class Checkpoints:
    """Save and load the checkpoints of node ``node`` (file extension ``ext``: ``pt`` or ``npz``) under ``root``."""

    def __init__(self, root: Path, node: str, ext: str, log: logging.Logger) -> None:
        if ext not in ("pt", "npz"):
            raise ValueError(f"checkpoint format must be pt or npz, got {ext!r}")
        self.root, self.node, self.ext, self.log = root, node, ext, log

    def save(self, episodes_done: int, state: dict[str, Any]) -> Path:
        """Write ``state``, the node's state after ``episodes_done`` episodes; prune older generations."""
        path = node_file(self.root, episodes_done, self.node, self.ext)
        write_atomic(path, lambda tmp: self._write(tmp, state))
        prune(self.root, self.node, self.ext)
        self.log.info("checkpoint after episode %d: %s", episodes_done - 1, path)
        return path

    def load(self, episodes_done: int, expect: dict[str, Any], restore: Callable[[dict[str, Any]], None]) -> None:
        """Hand ``restore`` the state saved after ``episodes_done`` episodes, whose entries ``expect`` names hold
        those values. ValueError ("cannot resume from <path>: ...") for a missing, unreadable or foreign file, or
        one that ``restore`` refuses (with a KeyError, ValueError or RuntimeError)."""
        path = node_file(self.root, episodes_done, self.node, self.ext)
        try:
            state = self._read(path)
            held = {k: state[k] for k in expect}
            if any(np.asarray(held[k]).tolist() != v for k, v in expect.items()):
                raise ValueError("it holds " + ", ".join(f"{k} {np.asarray(v).tolist()}" for k, v in held.items())
                                 + "; expected " + ", ".join(f"{k} {v}" for k, v in expect.items()))
            restore(state)
        except (OSError, KeyError, ValueError, RuntimeError) as exc:
            raise ValueError(f"cannot resume from {path}: {exc}") from None
        self.log.info("resuming at episode %d from %s", episodes_done, path)

    def _write(self, tmp: Path, state: dict[str, Any]) -> None:
        if self.ext == "pt":
            import torch

            torch.save(state, tmp)
        else:
            with open(tmp, "wb") as f:  # a file object: np.savez would add ".npz" to a name
                np.savez(f, **state)

    def _read(self, path: Path) -> dict[str, Any]:
        if self.ext == "pt":
            import torch

            return torch.load(path, weights_only=True)
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
