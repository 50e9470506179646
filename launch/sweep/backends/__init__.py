"""Where a sweep's seed slices run: this process, local worker processes, or Ray actors.

A backend opens one engine per method. Every engine has the interface of
:class:`launch.sweep.engine.SweepEngine` (``run_block``, ``evaluate``, ``state_dict``,
``load_state_dict``, ``close``) and gives the same episodes: seeds are independent, each slice is a ``SweepEngine`` over
a contiguous run of the seeds, and the driver (:mod:`launch.sweep.runner`) keeps the block barrier,
the metrics files and the checkpoints whatever the backend. So a sweep may continue on another
backend, or with another number of slices.

- :class:`LocalBackend`: one process, or ``workers`` spawned processes (:mod:`.processes`);
- :class:`launch.sweep.backends.ray.RayBackend`: Ray actors across a cluster's nodes (the ``ray`` extra).
"""

from __future__ import annotations

import os

from launch.sweep.backends.base import Backend, BackendError, Engine
from launch.sweep.backends.processes import ShardedEngine, open_engine


class LocalBackend:
    """This machine: in this process for one worker, else spawned worker processes.

    ``spawn`` puts even one worker in its own process (``kth grid`` runs sweeps side by side).
    """

    name = "processes"

    def __init__(self, spawn: bool = False) -> None:
        self.spawn = spawn
        self.cpus = len(os.sched_getaffinity(0))

    def open(self, env_cfg, method, n_episodes: int, seeds, learner_cfg, transfer_cfg,
             workers: int = 1, threads: int = 1) -> Engine:
        """One method's engine over ``seeds``."""
        if self.spawn and workers == 1:
            return ShardedEngine(env_cfg, method, n_episodes, seeds, learner_cfg, transfer_cfg, 1, threads)
        return open_engine(env_cfg, method, n_episodes, seeds, learner_cfg, transfer_cfg, workers, threads)

    def describe(self, engine: Engine) -> dict:
        """``in-process``, or the worker processes' seed slices."""
        if not isinstance(engine, ShardedEngine):
            return {"backend": "in-process"}
        return {"backend": self.name, "slices": [{"seeds": [int(p[0]), int(p[-1])]} for p in engine.slices]}

    def close(self) -> None:
        """Nothing is held between engines."""


def open_backend(ray: str | None, spawn: bool = False) -> Backend:
    """The local backend, or with ``ray`` (an address, or ``"local"`` to start Ray on this machine) a Ray one.

    Raises :class:`BackendError` when Ray is not installed or the address does not answer.
    """
    if ray is None:
        return LocalBackend(spawn)
    try:
        from launch.sweep.backends.ray import RayBackend
    except ImportError as err:
        raise BackendError(f"--ray needs Ray: pip install -e '.[ray]' ({err})") from None
    return RayBackend(None if ray == "local" else ray)
