"""The sweep engine split over worker processes by seed, to use every core.

Seeds are independent, so each worker runs a :class:`SweepEngine` over a contiguous slice of the
seeds and the results are concatenated in seed order. A learner's numbers depend only on its own
row and the per-row shapes (see :mod:`agent_node.qnet_torch`), so the episodes are the same whatever
the number of workers; a checkpoint is one state of all rows, so a sweep can resume with another
number of workers.

The parent talks to each worker over a private pipe (spawned children only, never a socket). What
crosses it are plain arrays in ``.npy`` form, loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import signal
from typing import Any, Callable

import numpy as np
import torch

from launch.sweep.backends.base import BackendError, join_states, seed_slices, split_state
from launch.sweep.engine import RESULT_FIELDS, EpisodeResult, SweepEngine
from protocol.stop_signals import STOP_SIGNALS


def _pack(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _unpack(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _worker(conn, engine_args: tuple, engine_kwargs: dict, threads: int) -> None:
    """Serve ``block``, ``eval``, ``state`` and ``load`` requests until ``stop`` or the pipe closes."""
    for sig in STOP_SIGNALS:  # Ctrl-C, kill and hang-up are the parent's to handle (finish the block); the worker
        signal.signal(sig, signal.SIG_IGN)  # ends when the parent says stop or its pipe closes
    torch.set_num_threads(threads)
    engine = SweepEngine(*engine_args, **engine_kwargs)
    try:
        while True:
            request = conn.recv_bytes()
            op, _, arg = request.partition(b" ")
            if op == b"block":
                first, stop = map(int, arg.split())
                results = []
                for e in range(first, stop):
                    results.append(engine.run_episode(e))
                    conn.send_bytes(b".")  # one episode done (progress)
                conn.send_bytes(_pack({f: np.stack([getattr(r, f) for r in results]) for f in RESULT_FIELDS}))
            elif op == b"eval":
                conn.send_bytes(_pack({"outcomes": engine.evaluate(int(arg))}))
            elif op == b"state":
                conn.send_bytes(_pack(engine.state_dict()))
            elif op == b"load":
                engine.load_state_dict(_unpack(arg))
                conn.send_bytes(b"ok")
            elif op == b"stop":
                return
            else:
                raise ValueError(f"unknown request {op!r}")
    except (EOFError, BrokenPipeError):  # the parent is gone: nothing to report to
        return


class ShardedEngine:
    """A :class:`SweepEngine` over ``seeds`` run as ``workers`` processes, one contiguous seed slice each."""

    def __init__(self, env_cfg, method, n_episodes: int, seeds, learner_cfg=None, transfer_cfg=None,
                 workers: int = 2, threads: int = 1) -> None:
        self.n_agents = env_cfg.n_agents
        self.slices = seed_slices(seeds, workers)
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for part in self.slices:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, daemon=True, name=f"kth-sweep-{part[0]}-{part[-1]}",
                               args=(child, (env_cfg, method, n_episodes, part),
                                     {"learner_cfg": learner_cfg, "transfer_cfg": transfer_cfg}, threads))
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    def run_episode(self, episode: int) -> EpisodeResult:
        """Play and learn one episode in every worker; the results in seed order."""
        return self.run_block(episode, episode + 1)[0]

    def _send_all(self, requests: list[bytes]) -> None:
        """One request to each worker (they then work at once)."""
        for conn, proc, req in zip(self._conns, self._procs, requests):
            try:
                conn.send_bytes(req)
            except OSError:
                self._died(proc)

    def _ask_all(self, requests: list[bytes]) -> list[bytes]:
        """Send one request to each worker, then gather the replies in order."""
        self._send_all(requests)
        replies = []
        for conn, proc in zip(self._conns, self._procs):
            try:
                replies.append(conn.recv_bytes())
            except (EOFError, OSError):
                self._died(proc)
        return replies

    @staticmethod
    def _died(proc) -> None:
        proc.join(timeout=5)
        raise BackendError(f"sweep worker {proc.name} died (exit code {proc.exitcode})") from None

    def run_block(self, first: int, stop: int, on_episode: Callable[[], None] = lambda: None) -> list[EpisodeResult]:
        """Play and learn episodes ``first .. stop - 1``; each worker goes through them at its own pace.

        ``on_episode`` is called once per episode finished by every worker (for a progress bar).
        """
        self._send_all([b"block %d %d" % (first, stop)] * len(self._conns))
        done = [0] * len(self._conns)
        parts: list[dict | None] = [None] * len(self._conns)
        shown = 0
        while any(p is None for p in parts):
            pending = [self._conns[i] for i, p in enumerate(parts) if p is None]
            for i in [self._conns.index(c) for c in mp_connection.wait(pending, timeout=0.5)]:
                try:
                    msg = self._conns[i].recv_bytes()
                except (EOFError, OSError):
                    self._died(self._procs[i])
                if msg == b".":
                    done[i] += 1
                else:
                    parts[i] = _unpack(msg)
            if not all(p.is_alive() for p in self._procs):
                self._died(next(p for p in self._procs if not p.is_alive()))
            for _ in range(min(done) - shown):
                on_episode()
            shown = min(done)
        return [EpisodeResult(*(np.concatenate([p[f][k] for p in parts]) for f in RESULT_FIELDS))
                for k in range(stop - first)]

    def evaluate(self, n_episodes: int) -> np.ndarray:
        """(S, M, n) outcomes of M greedy episodes in every worker, in seed order (see :meth:`SweepEngine.evaluate`)."""
        parts = self._ask_all([b"eval %d" % n_episodes] * len(self._conns))
        return np.concatenate([_unpack(p)["outcomes"] for p in parts])

    def state_dict(self) -> dict[str, np.ndarray]:
        """The learner state of all rows, as one :class:`SweepEngine` of every seed would give it."""
        return join_states([_unpack(r) for r in self._ask_all([b"state"] * len(self._conns))])

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state_dict` (of any number of workers) into the workers' slices."""
        self._ask_all([b"load " + _pack(piece) for piece in split_state(state, self.slices, self.n_agents)])

    def worker_pids(self) -> list[int]:
        """The worker processes' ids."""
        return [p.pid for p in self._procs]

    def close(self) -> None:
        """Stop the workers (they also exit when this process does)."""
        for conn in self._conns:
            try:
                conn.send_bytes(b"stop")
            except OSError:
                pass
            conn.close()
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()

    def __enter__(self) -> "ShardedEngine":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_engine(env_cfg, method, n_episodes: int, seeds, learner_cfg=None, transfer_cfg=None,
                workers: int = 1, threads: int = 1) -> SweepEngine | ShardedEngine:
    """The engine of one method: in this process for one worker, else split over ``workers`` processes."""
    if workers == 1:
        return SweepEngine(env_cfg, method, n_episodes, seeds, learner_cfg, transfer_cfg)
    return ShardedEngine(env_cfg, method, n_episodes, seeds, learner_cfg, transfer_cfg, workers, threads)
