"""Action choice over feasible actions: greedy, random and epsilon-greedy (docs/spec.md section 2)."""

from __future__ import annotations

import numpy as np


def epsilon(episode: int, n_episodes: int, start: float = 0.5, end: float = 0.005) -> float:
    """Linear annealing ``start - (start - end) * e / (N - 1)`` over 0-based episode e of N."""
    if n_episodes <= 1:
        return start
    return start - (start - end) * episode / (n_episodes - 1)


def greedy(q: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Index of the largest Q over feasible actions (ties to the lowest); 0 where none is feasible."""
    return np.where(mask, q, -np.inf).argmax(-1)


def random_feasible(mask: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The ``floor(u * k)``-th of the k feasible actions in ascending order; 0 where none is feasible."""
    count = mask.sum(-1)
    pick = np.minimum(np.floor(u * count).astype(np.int64), np.maximum(count - 1, 0))
    rank = np.cumsum(mask, axis=-1) - 1  # rank of each feasible action among the feasible ones
    hit = mask & (rank == pick[..., None])
    return np.where(count > 0, hit.argmax(-1), 0)


def epsilon_greedy(q: np.ndarray, mask: np.ndarray, eps: float, u: np.ndarray) -> np.ndarray:
    """Explore when ``u[..., 0] < eps`` (a random feasible action chosen by ``u[..., 1]``), else greedy.

    Only the rule some row uses is computed (an agent node's one row needs just one).
    """
    explore = u[..., 0] < eps
    if not explore.any():
        return greedy(q, mask)
    if explore.all():
        return random_feasible(mask, u[..., 1])
    return np.where(explore, random_feasible(mask, u[..., 1]), greedy(q, mask))
