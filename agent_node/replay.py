"""First-in-first-out replay buffers, one per learner, batched over the learner axis."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from agent_node import aligned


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


class ReplayBuffer:
    """B ring buffers of ``capacity`` transitions; the oldest is overwritten first.

    Storage is one float32 array :attr:`data` (B * capacity, 2D + 8), 64-byte aligned, so that a minibatch
    is one gather (the compiled kernel gathers from it directly); it is only ever changed in place. With
    ``kernel`` (the compiled learner step's module) :meth:`add` is its ``store``, the same writes in one call.
    """

    def __init__(self, batch: int, capacity: int, obs_dim: int, kernel: Any = None) -> None:
        self.capacity, self.obs_dim, self._kernel = capacity, obs_dim, kernel
        self.data = aligned.zeros((batch * capacity, 2 * obs_dim + 8), np.float32)
        self.size = np.zeros(batch, dtype=np.int64)
        self.ptr = np.zeros(batch, dtype=np.int64)

    def add(self, rows: np.ndarray, tr: Transitions) -> None:
        """Append row b of ``tr`` to buffer b for every b with ``rows[b]``."""
        if self._kernel is not None:
            c = np.ascontiguousarray
            self._kernel.store(self.data, self.capacity, self.size, self.ptr, c(rows, bool), c(tr.obs, np.float32),
                               c(tr.next_obs, np.float32), c(tr.action, np.int64), c(tr.reward, np.float32),
                               c(tr.next_mask, bool), c(tr.terminal, bool))
            return
        idx = rows.nonzero()[0]
        if idx.size == 0:
            return
        pos = self.ptr[idx]
        self.data[idx * self.capacity + pos] = (tr if idx.size == len(rows) else tr.take(idx)).pack()
        self.ptr[idx] = (pos + 1) % self.capacity
        self.size[idx] = np.minimum(self.size[idx] + 1, self.capacity)

    def index(self, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(k, K) storage rows of minibatches with replacement for buffers ``rows`` (k,): entry ``floor(u * size)``."""
        return rows[:, None] * self.capacity + np.floor(u * self.size[rows, None]).astype(np.int64)

    def gather(self, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(k, K, 2D + 8) packed minibatches for buffers ``rows`` (k,) at :meth:`index` ``(rows, u)``, u (k, K) in [0, 1).

        Gathered into a fresh aligned array: the torch path's inputs are views of it, laid out as a
        torch-allocated tensor of that shape would be.
        """
        flat = self.index(rows, u).reshape(-1)
        packed = aligned.empty((len(rows), u.shape[1], self.data.shape[1]), np.float32)
        np.take(self.data, flat, axis=0, out=packed.reshape(flat.size, -1))
        return packed
