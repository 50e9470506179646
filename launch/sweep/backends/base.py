"""What every backend shares: the engine and backend interfaces, and how seed slices and their states are cut and joined."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from agent_node.learner import BatchedLearner


class BackendError(RuntimeError):
    """A backend cannot start, or lost a slice mid-sweep; the message names what and where."""


class Engine(Protocol):
    """What the runner asks of an engine (see :class:`launch.sweep.engine.SweepEngine`)."""

    def run_block(self, first: int, stop: int, on_episode=...) -> list: ...
    def evaluate(self, n_episodes: int) -> np.ndarray: ...
    def state_dict(self) -> dict[str, np.ndarray]: ...
    def load_state_dict(self, state: dict[str, np.ndarray]) -> None: ...
    def close(self) -> None: ...


class Backend(Protocol):
    """Opens engines of one method each over ``workers`` seed slices; ``describe`` says where they run (plain data).

    ``cpus`` is how many slices can run at once (usable cores, or the Ray cluster's CPUs).
    """

    name: str
    cpus: int

    def open(self, env_cfg, method, n_episodes: int, seeds, learner_cfg, transfer_cfg,
             workers: int, threads: int) -> Engine: ...
    def describe(self, engine: Engine) -> dict: ...
    def close(self) -> None: ...


def seed_slices(seeds, parts: int) -> list[np.ndarray]:
    """``seeds`` cut into ``parts`` contiguous slices (the first ones one longer), as every backend cuts them."""
    seeds = np.asarray(seeds, dtype=np.int64)
    if not 1 <= parts <= len(seeds):
        raise ValueError(f"workers must be in 1 .. {len(seeds)} (the number of seeds), got {parts}")
    return list(np.array_split(seeds, parts))


def split_state(state: dict[str, np.ndarray], slices: list[np.ndarray], n_agents: int) -> list[dict[str, np.ndarray]]:
    """A whole :meth:`state_dict` cut into the slices' states."""
    pieces, start = [], 0
    for part in slices:
        stop = start + len(part) * n_agents
        pieces.append(BatchedLearner.slice_state(state, start, stop))
        start = stop
    return pieces


def join_states(pieces: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The slices' states as one :meth:`state_dict` of all rows (inverse of :func:`split_state`)."""
    return BatchedLearner.concat_states(pieces)
