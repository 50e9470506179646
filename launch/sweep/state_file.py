"""A sweep's learner state on disk (``checkpoints/<method>.pt``, ``<method>.ep<K>.pt``): one ``torch.save``
of tensors, read with ``torch.load(weights_only=True)`` (no code runs on load).

The format of every sweep directory written so far; the learners hold numpy arrays
(:meth:`BatchedLearner.state_dict`), converted here without copying.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from protocol.run_files import write_atomic


def save(path: Path, state: dict[str, np.ndarray]) -> None:
    """Write ``state`` (a :meth:`BatchedLearner.state_dict`) to ``path`` atomically, as tensors."""
    tensors = {k: torch.from_numpy(v) for k, v in state.items()}
    write_atomic(path, lambda tmp: torch.save(tensors, tmp))


def load(path: Path) -> dict[str, np.ndarray]:
    """The state :func:`save` wrote, as numpy arrays."""
    return {k: v.numpy() for k, v in torch.load(path, weights_only=True).items()}
