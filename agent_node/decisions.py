"""What a learner decides in a step, as arrays over its rows: its own choice and advisors' answers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Decision:
    """A learner's own choice in one step, before any advice."""

    q: np.ndarray  # (B, 5) float32: Q(o, .) of the online network
    action: np.ndarray  # (B,) int64: epsilon-greedy over feasible actions
    max_q: np.ndarray  # (B,) float64: M after this choice (committed at the end of the step)
    significance: np.ndarray  # (B,) float64: h = Q(o, a_own) / M


@dataclass
class Answers:
    """Advisors' answers to one query each: (B,) arrays, or (B, K) when gathered per advisee."""

    gives: np.ndarray  # bool: an answer is sent
    action: np.ndarray  # int64: the advised action (greedy over the advisee's mask)
    successes: np.ndarray  # int64: l_j (KT rules)
    significance: np.ndarray  # float64: h_j (KT rules)

    @staticmethod
    def none(b: int, k: int) -> "Answers":
        """(b, k) answers of which none is given."""
        return Answers(np.zeros((b, k), bool), np.zeros((b, k), np.int64), np.zeros((b, k), np.int64),
                       np.zeros((b, k), np.float64))
