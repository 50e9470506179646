"""n(s) per learner for the AdHoc rules (docs/spec.md section 3.4)."""

from __future__ import annotations

from typing import Sequence

import numpy as np


class VisitCounts:
    """n(s) per learner for the AdHoc rules; MNT observations are discrete, so the bytes are the key."""

    def __init__(self, batch: int) -> None:
        self._counts: list[dict[bytes, int]] = [{} for _ in range(batch)]

    @staticmethod
    def keys(obs: np.ndarray) -> list[bytes]:
        """One key per row of ``obs`` (B, D)."""
        return [row.tobytes() for row in np.ascontiguousarray(obs, dtype=np.float32)]

    def get(self, keys: Sequence[bytes], rows: np.ndarray | None = None) -> np.ndarray:
        """n(s) of row b (or of row ``rows[k]``) for state ``keys[b]`` (``keys[k]``)."""
        counts = self._counts if rows is None else [self._counts[r] for r in rows]
        return np.array([c.get(k, 0) for c, k in zip(counts, keys)], dtype=np.int64)

    def add(self, rows: np.ndarray, keys: Sequence[bytes]) -> None:
        """Count one visit of ``keys[b]`` for every row b in ``rows``."""
        for b in np.flatnonzero(rows):
            counts = self._counts[b]
            counts[keys[b]] = counts.get(keys[b], 0) + 1

    def to_arrays(self, obs_dim: int) -> dict[str, np.ndarray]:
        """Plain arrays (row, observation, count) for a checkpoint."""
        rows = [b for b, c in enumerate(self._counts) for _ in c]
        obs = [np.frombuffer(k, dtype=np.float32) for c in self._counts for k in c]
        return {
            "visit_rows": np.array(rows, dtype=np.int64),
            "visit_obs": np.stack(obs) if obs else np.zeros((0, obs_dim), np.float32),
            "visit_counts": np.array([v for c in self._counts for v in c.values()], dtype=np.int64),
        }

    def load_arrays(self, rows: np.ndarray, obs: np.ndarray, counts: np.ndarray) -> None:
        """Restore what :meth:`to_arrays` wrote."""
        for c in self._counts:
            c.clear()
        for b, key, n in zip(rows.tolist(), self.keys(obs), counts.tolist()):
            self._counts[b][key] = n
