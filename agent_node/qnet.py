"""The Q-network of every learner: an MLP ``obs -> hidden -> hidden -> 5`` with sigmoid units and output.

Its weights are numpy arrays with a leading batch-of-learners axis B: the sweep engine holds every
(seed, agent) learner in one set of arrays, an agent node holds a batch of one. The compiled kernel
(agent_node/kernel.py) computes on them as they are; the torch path (:mod:`agent_node.qnet_torch`)
computes on torch views of the same memory, made only when it runs, so a learner on the kernel path
never imports torch. The arrays are 64-byte aligned (:mod:`agent_node.aligned`), as torch-allocated
tensors are, so both paths see the layout the torch path was written against.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from agent_node import aligned
from protocol.constants import N_ACTIONS
from protocol.keyed_random import Purpose, uniforms

if TYPE_CHECKING:
    import torch


@dataclass
class QNet:
    """Weights of B networks, float32, 64-byte aligned and C-contiguous.

    The weights are only ever changed in place (never rebound), so the torch views and the torch path's
    workspaces kept here stay valid.
    """

    w1: np.ndarray  # (B, D, H)
    b1: np.ndarray  # (B, 1, H)
    w2: np.ndarray  # (B, H, H)
    b2: np.ndarray  # (B, 1, H)
    w3: np.ndarray  # (B, H, A)
    b3: np.ndarray  # (B, 1, A)
    #: The torch path's per-input-shape workspaces (agent_node.qnet_torch).
    work: dict[tuple[int, ...], Any] = field(default_factory=dict, init=False, repr=False, compare=False)
    _tensors: tuple["torch.Tensor", ...] | None = field(default=None, init=False, repr=False, compare=False)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The parameters in a fixed order (the compiled kernel's inputs)."""
        return (self.w1, self.b1, self.w2, self.b2, self.w3, self.b3)

    def tensors(self) -> tuple["torch.Tensor", ...]:
        """torch views of :meth:`arrays` (the same memory), made at the first call: the torch path's parameters.

        Made outside inference mode even when the first call is inside it, so that they can be updated in place
        (``index_copy_``) anywhere.
        """
        if self._tensors is None:
            import torch

            with torch.inference_mode(False):
                self._tensors = tuple(torch.from_numpy(a) for a in self.arrays())
        return self._tensors

    @staticmethod
    def of_tensors(tensors: tuple["torch.Tensor", ...]) -> "QNet":
        """Networks over the memory of torch tensors in :meth:`arrays` order (the torch path's row selections)."""
        net = QNet(*(t.numpy() for t in tensors))
        net._tensors = tuple(tensors)
        return net

    def clone(self) -> "QNet":
        """An independent copy (used for the target network)."""
        return QNet(*(aligned.copy(a) for a in self.arrays()))


def init_qnet(seeds: np.ndarray, agents: np.ndarray, obs_dim: int, hidden: int) -> QNet:
    """Initial weights from the keyed generator, uniform in +-1/sqrt(fan_in) as torch's Linear.

    Row b of the batch is the network of learner ``(seeds[b], agents[b])``.
    """
    shapes = [(obs_dim, hidden), (1, hidden), (hidden, hidden), (1, hidden), (hidden, N_ACTIONS), (1, N_ACTIONS)]
    fan_in = [obs_dim, obs_dim, hidden, hidden, hidden, hidden]
    total = sum(a * b for a, b in shapes)
    u = uniforms(np.asarray(seeds), np.asarray(agents), 0, 0, Purpose.INIT_WEIGHTS, total)  # (B, total)
    params, start = [], 0
    for (rows, cols), fan in zip(shapes, fan_in):
        bound = 1.0 / np.sqrt(fan)
        block = u[:, start : start + rows * cols].reshape(-1, rows, cols)
        params.append(aligned.copy(((2.0 * block - 1.0) * bound).astype(np.float32)))
        start += rows * cols
    return QNet(*params)
