"""First-in-first-out replay buffers, one per learner, batched over the learner axis."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Transitions:
    """One transition per learner row: ``<o, a, r, o', next mask, terminal>`` (docs/spec.md section 2)."""

    obs: np.ndarray  # (B, D) float32
    action: np.ndarray  # (B,) int64
    reward: np.ndarray  # (B,) float32
    next_obs: np.ndarray  # (B, D) float32
    next_mask: np.ndarray  # (B, 5) bool: feasible actions in o'
    terminal: np.ndarray  # (B,) bool: target, mine or collision (a time-out is not terminal)

    def take(self, index: np.ndarray) -> "Transitions":
        """Rows ``index`` of every field."""
        return Transitions(*(getattr(self, f)[index] for f in self.__dataclass_fields__))

    def pack(self) -> np.ndarray:
        """(B, 2D + 8) float32 rows ``[obs, next_obs, action, reward, next_mask(5), terminal]``."""
        return np.concatenate(
            [self.obs, self.next_obs, self.action[:, None], self.reward[:, None], self.next_mask,
             self.terminal[:, None]], axis=1, dtype=np.float32)


@dataclass
class Minibatch:
    """Transitions with a sample axis: (k, K, ...).

    The observations are tensors (the networks' inputs, views of the packed rows as the matmuls
    have always seen them); the rest are numpy arrays, used by cheap elementwise numpy code.
    """

    obs: torch.Tensor  # (k, K, D) float32
    action: np.ndarray  # (k, K) int64
    reward: np.ndarray  # (k, K) float32
    next_obs: torch.Tensor  # (k, K, D) float32
    next_mask: np.ndarray  # (k, K, 5) bool
    terminal: np.ndarray  # (k, K) bool

    @staticmethod
    def unpack(packed: np.ndarray, obs_dim: int) -> "Minibatch":
        """Split rows laid out as by :meth:`Transitions.pack`; the observations are tensor views of ``packed``."""
        d, p = obs_dim, packed
        return Minibatch(torch.from_numpy(p[..., :d]), p[..., 2 * d].astype(np.int64), p[..., 2 * d + 1],
                         torch.from_numpy(p[..., d : 2 * d]), p[..., 2 * d + 2 : 2 * d + 7] > 0.5,
                         p[..., 2 * d + 7] > 0.5)


class ReplayBuffer:
    """B ring buffers of ``capacity`` transitions; the oldest is overwritten first.

    Storage is one float32 tensor (B * capacity, 2D + 8) so that a minibatch is one gather; it is
    read and written through a numpy view of the same memory (numpy indexing costs far less per call).
    """

    def __init__(self, batch: int, capacity: int, obs_dim: int) -> None:
        self.capacity, self.obs_dim = capacity, obs_dim
        self.data = torch.zeros((batch * capacity, 2 * obs_dim + 8), dtype=torch.float32)
        self._rows = self.data.numpy()  # shares memory with self.data (updated in place only)
        self.size = np.zeros(batch, dtype=np.int64)
        self.ptr = np.zeros(batch, dtype=np.int64)

    def add(self, rows: np.ndarray, tr: Transitions) -> None:
        """Append row b of ``tr`` to buffer b for every b with ``rows[b]``."""
        idx = rows.nonzero()[0]
        if idx.size == 0:
            return
        pos = self.ptr[idx]
        self._rows[idx * self.capacity + pos] = (tr if idx.size == len(rows) else tr.take(idx)).pack()
        self.ptr[idx] = (pos + 1) % self.capacity
        self.size[idx] = np.minimum(self.size[idx] + 1, self.capacity)

    @property
    def rows(self) -> np.ndarray:
        """The storage as a numpy array (B * capacity, 2D + 8), the same memory as :attr:`data`."""
        return self._rows

    def index(self, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(k, K) storage rows of minibatches with replacement for buffers ``rows`` (k,): entry ``floor(u * size)``."""
        return rows[:, None] * self.capacity + np.floor(u * self.size[rows, None]).astype(np.int64)

    def sample(self, rows: np.ndarray, u: np.ndarray) -> Minibatch:
        """Minibatches for buffers ``rows`` (k,) at :meth:`index` ``(rows, u)``, u (k, K) in [0, 1).

        The rows are gathered into a fresh torch tensor, so the network inputs have the alignment
        and strides of the former ``index_select`` result.
        """
        flat = self.index(rows, u).reshape(-1)
        packed = torch.empty((len(rows), u.shape[1], self._rows.shape[1]), dtype=torch.float32).numpy()
        np.take(self._rows, flat, axis=0, out=packed.reshape(flat.size, -1))
        return Minibatch.unpack(packed, self.obs_dim)
