"""Seed slices as Ray actors across a cluster's nodes (the optional ``ray`` extra).

Each actor holds one :class:`SweepEngine` over a contiguous seed slice, created from plain data (the
config dataclasses as dicts); episodes, learner states and placements come back as numpy arrays
and plain dicts through Ray's object store. The driver asks every actor for episode ``e`` and
waits for all of them before counting the episode done, so the runner's block barrier, metrics and
checkpoints are those of the other backends and the episodes the same for any number of actors or
nodes. An actor is never restarted and its calls are never retried (its learners would restart
from nothing), and this driver pins no lineage, so Ray never reconstructs a lost reply: a lost node
or worker is a :class:`BackendError` naming the slice and the node, and the sweep continues from
its last checkpoint with ``--resume``, on Ray or not. The driver does not wait on a reply blindly:
every :data:`POLL_S` it looks up whether the actor's node is still alive in the cluster's node
table, which Ray's health checks (:data:`HEALTH_CHECKS`, for a cluster started here; ``ray start``
takes the same settings as ``RAY_<name>`` variables) keep to within seconds of a node's death.

Ray serialises with pickle between the members of one cluster: join only a cluster you run
yourself (docs/security.md). Started here (``--ray`` with no address), Ray uses a fresh token
of this session (token authentication), no dashboard and no usage reporting.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
from dataclasses import MISSING, asdict, fields, is_dataclass
from typing import Callable

import numpy as np
import ray
import ray.exceptions
import ray.job_config
import torch

from agent_node.config import LearnerConfig, TransferConfig
from agent_node.methods import Method
from env_server.mnt_core import MNTConfig
from launch.sweep.backends.base import BackendError, join_states, seed_slices, split_state
from launch.sweep.engine import RESULT_FIELDS, EpisodeResult, SweepEngine

#: Seconds to wait for the actors of one method to start (a worker process importing torch on a busy node).
PLACE_TIMEOUT_S = 180.0
#: Calls per actor and block of episodes (so progress moves ten times per block).
CHUNKS = 10
#: Seconds to wait for a Ray address to accept a TCP connection before calling it unreachable.
CONNECT_TIMEOUT_S = 5.0
#: Seconds between two looks at the actor's node while the driver waits for its reply.
POLL_S = 1.0
#: Ray's failure detection of a node (its GCS health-checks every raylet): a check each second, a node dead
#: after 5 checks in a row that fail or go unanswered for 5 s (Ray's defaults: every 3 s, 5 failures, 10 s).
HEALTH_CHECKS = {"health_check_period_ms": 1000, "health_check_timeout_ms": 5000, "health_check_failure_threshold": 5}


@ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)
class _Slice:
    """One seed slice's engine in a Ray worker process."""

    def __init__(self, env: dict, method: dict, n_episodes: int, seeds: np.ndarray, learner: dict,
                 transfer: dict, threads: int) -> None:
        torch.set_num_threads(threads)
        self.engine = SweepEngine(_from_plain(MNTConfig, env), _from_plain(Method, method), n_episodes, seeds,
                                  _from_plain(LearnerConfig, learner), _from_plain(TransferConfig, transfer))

    def where(self) -> dict:
        """The node and process this actor runs in."""
        return {"node_id": ray.get_runtime_context().get_node_id(), "node_ip": ray.util.get_node_ip_address(),
                "host": socket.gethostname(), "pid": os.getpid()}

    def episodes(self, first: int, stop: int) -> dict[str, np.ndarray]:
        """Play and learn episodes ``first .. stop - 1`` of the slice's seeds; each field stacked over them."""
        results = self.engine.run_block(first, stop)
        return {f: np.stack([getattr(r, f) for r in results]) for f in RESULT_FIELDS}

    def evaluate(self, n_episodes: int) -> np.ndarray:
        """(S, M, n) outcomes of M greedy episodes of the slice's seeds (see :meth:`SweepEngine.evaluate`)."""
        return self.engine.evaluate(n_episodes)

    def state(self) -> dict[str, np.ndarray]:
        """The slice's learner state."""
        return self.engine.state_dict()

    def load(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state` (arrays from the object store are read-only; the learner copies them in)."""
        self.engine.load_state_dict(state)


class RayEngine:
    """A :class:`SweepEngine` over ``seeds`` run as Ray actors, one contiguous seed slice each."""

    def __init__(self, env_cfg, method, n_episodes: int, seeds, learner_cfg=None, transfer_cfg=None,
                 workers: int = 1, threads: int = 1) -> None:
        self.n_agents, self.method = env_cfg.n_agents, method.name
        self.slices = seed_slices(seeds, workers)
        plain = (asdict(env_cfg), asdict(method), n_episodes)
        learner, transfer = asdict(learner_cfg or LearnerConfig()), asdict(transfer_cfg or TransferConfig())
        self._actors = [_Slice.options(scheduling_strategy="SPREAD").remote(*plain, part, learner, transfer, threads)
                        for part in self.slices]
        self.placement: list[dict] = [{} for _ in self.slices]
        try:
            self.placement = ray.get([a.where.remote() for a in self._actors], timeout=PLACE_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            self.close()
            free = ray.available_resources().get("CPU", 0)
            raise BackendError(f"{workers} Ray actors of {self.method} were not all placed within "
                               f"{PLACE_TIMEOUT_S:.0f} s (one CPU each; {free:g} CPUs free)") from None
        except ray.exceptions.RayError as err:
            self.close()
            raise BackendError(f"a Ray actor of {self.method} did not start: {_first_line(err)}") from None

    def _get(self, i: int, ref):
        """``ray.get`` of actor ``i``'s reply; a lost actor or node is a :class:`BackendError` naming both, raised
        as soon as Ray fails the call or marks the actor's node dead."""
        while True:
            try:
                return ray.get(ref, timeout=POLL_S)
            except ray.exceptions.GetTimeoutError:
                if not _node_alive(self.placement[i].get("node_id")):
                    raise self._lost(i, "was lost", "Ray marked its node dead") from None
            except ray.exceptions.RayError as err:
                lost = "failed" if isinstance(err, ray.exceptions.RayTaskError) else "was lost"
                raise self._lost(i, lost, _first_line(err)) from None

    def _lost(self, i: int, what: str, why: str) -> BackendError:
        part, where = self.slices[i], self.placement[i]
        return BackendError(
            f"the Ray actor of {self.method} seeds {part[0]}..{part[-1]} on node {where.get('node_ip', '?')} "
            f"({where.get('node_id', '?')[:12]}, pid {where.get('pid', '?')}) {what}: {why}")

    def run_episode(self, episode: int) -> EpisodeResult:
        """Play and learn one episode in every actor; the results in seed order."""
        return self.run_block(episode, episode + 1)[0]

    def run_block(self, first: int, stop: int, on_episode: Callable[[], None] = lambda: None) -> list[EpisodeResult]:
        """Episodes ``first .. stop - 1``: every actor is sent them all at once, in :data:`CHUNKS` calls (one
        Ray call per episode cost the driver ~1 ms of CPU each), and goes at its own pace; ``on_episode`` is
        called once per episode finished by every actor, a chunk at a time."""
        step = -(-(stop - first) // CHUNKS)
        bounds = [(e, min(e + step, stop)) for e in range(first, stop, step)]
        refs = [[a.episodes.remote(a0, a1) for a0, a1 in bounds] for a in self._actors]
        results = []
        for k, (a0, a1) in enumerate(bounds):
            parts = [self._get(i, refs[i][k]) for i in range(len(self._actors))]
            for j in range(a1 - a0):
                results.append(EpisodeResult(*(np.concatenate([p[f][j] for p in parts]) for f in RESULT_FIELDS)))
                on_episode()
        return results

    def evaluate(self, n_episodes: int) -> np.ndarray:
        """(S, M, n) outcomes of M greedy episodes in every actor, in seed order."""
        refs = [a.evaluate.remote(n_episodes) for a in self._actors]
        return np.concatenate([self._get(i, r) for i, r in enumerate(refs)])

    def state_dict(self) -> dict[str, np.ndarray]:
        """The learner state of all rows, as one :class:`SweepEngine` of every seed would give it."""
        refs = [a.state.remote() for a in self._actors]
        return join_states([self._get(i, r) for i, r in enumerate(refs)])

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state_dict` (of any number of slices) into the actors' slices."""
        pieces = split_state(state, self.slices, self.n_agents)
        refs = [a.load.remote(p) for a, p in zip(self._actors, pieces)]
        for i, r in enumerate(refs):
            self._get(i, r)

    def worker_pids(self) -> list[int]:
        """The actors' process ids (on their nodes)."""
        return [p.get("pid") for p in self.placement]

    def close(self) -> None:
        """End the actors."""
        for a in self._actors:
            ray.kill(a, no_restart=True)

    def __enter__(self) -> "RayEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RayBackend:
    """Connect to the Ray cluster at ``address`` (HOST:PORT), or start one on this machine for ``None``."""

    name = "ray"

    def __init__(self, address: str | None = None) -> None:
        os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
        self.address = address or "local"
        job = ray.job_config.JobConfig(_disable_job_level_lineage_reconstruction=True)
        if address is None:
            os.environ.setdefault("RAY_AUTH_MODE", "token")
            os.environ.setdefault("RAY_worker_niceness", "0")  # Ray's default 15 would yield to any other process
            if not (os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")):
                os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)  # this session's, not written to ~/.ray
            ray.init(num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False, log_to_driver=False,
                     logging_level=logging.WARNING, object_store_memory=256 << 20, job_config=job,
                     _system_config=HEALTH_CHECKS)
        else:
            _check_answers(address)
            try:
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING, job_config=job)
            except Exception as err:  # ConnectionError, AuthenticationError, version mismatch, ...
                raise BackendError(f"cannot join the Ray cluster at {address}: {_first_line(err)}") from None
        self.cpus = int(ray.cluster_resources().get("CPU", 0))
        if self.cpus < 1:
            self.close()
            raise BackendError(f"the Ray cluster at {self.address} has no CPUs")

    def open(self, env_cfg, method, n_episodes: int, seeds, learner_cfg, transfer_cfg,
             workers: int = 1, threads: int = 1) -> RayEngine:
        """One method's engine as ``workers`` actors (one CPU each; at most :attr:`cpus` can be placed)."""
        return RayEngine(env_cfg, method, n_episodes, seeds, learner_cfg, transfer_cfg, workers, threads)

    def describe(self, engine: RayEngine) -> dict:
        """The cluster and the node of each slice."""
        return {"backend": self.name, "address": self.address,
                "slices": [{"seeds": [int(p[0]), int(p[-1])], **where}
                           for p, where in zip(engine.slices, engine.placement)]}

    def close(self) -> None:
        """Leave the cluster (and stop it if it was started here)."""
        ray.shutdown()


def _check_answers(address: str) -> None:
    """A one-line :class:`BackendError` unless ``address`` is HOST:PORT and accepts a TCP connection."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise BackendError(f"--ray address must be HOST:PORT (the head's GCS port), got {address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise BackendError(f"no Ray cluster answers at {address}: {err.strerror or err}") from None


def _node_alive(node_id: str | None) -> bool:
    """Whether the cluster's node table holds node ``node_id`` as alive (True when it is not known here)."""
    alive = {n["NodeID"]: n["Alive"] for n in ray.nodes()}
    return alive.get(node_id, True)


def _from_plain(cls, data: dict):
    """A dataclass from its :func:`dataclasses.asdict`, fields whose default is a dataclass rebuilt as that type."""
    kwargs = {}
    for f in fields(cls):
        if not f.init or f.name not in data:
            continue
        value = data[f.name]
        if isinstance(value, dict) and f.default is not MISSING and is_dataclass(f.default):
            value = _from_plain(type(f.default), value)
        kwargs[f.name] = value
    return cls(**kwargs)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__
