"""``kth run --from-sweep DIR --seed S --at-episode K --episodes M``: real processes from a sweep's state.

A sweep keeps the learners' state of all its rows before episode K (``kth sweep --keep-checkpoints-at K``,
``checkpoints/<method>.ep<K>.pt``, one :meth:`BatchedLearner.state_dict`). This module checks the request
against the sweep, takes the rows of seed S apart into the nodes' checkpoint files of episode K (each
agent's learner row with fresh counters; the env server's outcomes of episodes 0 .. K-1 from the sweep's
``outcomes/<method>.npy``, its step counts 0: the run counts from K) and sets the run up as a resume at K
that stops before K + M (at K = 0 a fresh start: the nodes build the sweep's initial state). The run takes the sweep's configuration whole (scenario, overrides, learner,
transfer rules, KT-Hybrid's switch and the sweep's episode count N, on which the exploration schedule and
the default switch depend), so its episodes K .. K+M-1 are the sweep's: any option given that would change
the numbers and differs from the sweep's is refused.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from launch.run.config import ConfigError, RunConfig

#: RunConfig fields a from-sweep run takes from the sweep (the numbers depend on them).
FROM_SWEEP = ("scenario", "method", "episodes", "seed", "switch_episode", "reading_set", "env_overrides", "learner",
              "transfer")


def _sweep(sweep_dir: Path):
    from launch.sweep.config import SweepConfig

    try:
        saved = json.loads((Path(sweep_dir) / "config.json").read_text())["config"]
        return SweepConfig.from_json(saved)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"--from-sweep {sweep_dir}: not a kth sweep directory (no readable config.json: "
                          f"{type(exc).__name__})") from None


def _differences(sweep, given: dict, env: dict, learner: dict, transfer: dict) -> list[str]:
    """The options given that differ from the sweep's (their resolved values compared)."""
    from agent_node.config import LearnerConfig, TransferConfig
    from env_server.mnt_core import scenario_config

    out = []
    if "scenario" in given and given["scenario"] != sweep.scenario:
        out.append(f"--scenario {given['scenario']} (the sweep's: {sweep.scenario})")
    if "reading_set" in given and given["reading_set"] != sweep.reading_set:
        out.append(f"--reading-set {given['reading_set']} (the sweep's: {sweep.reading_set})")
    resolved = (("env", scenario_config(sweep.scenario, **sweep.env_overrides), env),
                ("learner", LearnerConfig(**sweep.learner), learner),
                ("transfer", TransferConfig(**sweep.transfer), transfer))
    for _, base, mine in resolved:
        for k, v in mine.items():
            if getattr(base, k) != v:
                out.append(f"--{k.replace('_', '-')} {v} (the sweep's: {getattr(base, k)})")
    return out


def from_sweep_config(sweep_dir: Path, at_episode: int, given: dict, env: dict, learner: dict,
                      transfer: dict) -> RunConfig:
    """The run's config: the sweep's for everything that affects the numbers, ``given`` for the rest.

    ``given`` holds the ``kth run`` options the user set (``episodes`` there is M, the episodes to play);
    ``env``, ``learner``, ``transfer`` the overrides given. ConfigError for every request the sweep cannot
    serve, before any process starts."""
    from launch.sweep.runner import kept_checkpoint

    sweep = _sweep(sweep_dir)
    method = given.get("method")
    if method is None:
        if len(sweep.methods) != 1:
            raise ConfigError(f"--from-sweep {sweep_dir}: the sweep holds methods {', '.join(sweep.methods)}; "
                              f"name one with --method")
        method = sweep.methods[0]
    if method not in sweep.methods:
        raise ConfigError(f"--from-sweep {sweep_dir}: the sweep holds no method {method} "
                          f"(it holds {', '.join(sweep.methods)})")
    seed = given.get("seed", 0)
    if seed not in sweep.seed_list:
        raise ConfigError(f"--from-sweep {sweep_dir}: the sweep holds no seed {seed} (it holds seeds "
                          f"{sweep.seed} .. {sweep.seed + sweep.seeds - 1})")
    if "episodes" not in given:
        raise ConfigError("--from-sweep needs --episodes M (the episodes to play from --at-episode on)")
    m = given["episodes"]
    if not kept_checkpoint(sweep_dir, method, at_episode).is_file():
        kept = sorted(int(p.name.rsplit(".ep", 1)[1][:-3]) for p in (Path(sweep_dir) / "checkpoints").glob(
            f"{method}.ep*.pt"))
        raise ConfigError(f"--from-sweep {sweep_dir}: no checkpoint of {method} at episode {at_episode} (kept: "
                          f"{', '.join(map(str, kept)) or 'none; sweep with --keep-checkpoints-at'})")
    if at_episode + m > sweep.episodes:
        raise ConfigError(f"--at-episode {at_episode} --episodes {m} goes beyond the sweep's {sweep.episodes} "
                          "episodes")
    switch = sweep.method(method).switch_episode
    if given.get("switch_episode") is not None and given["switch_episode"] != switch:
        raise ConfigError(f"--switch-episode {given['switch_episode']} differs from the sweep's ({switch})")
    diff = _differences(sweep, given, env, learner, transfer)
    if diff:
        raise ConfigError(f"--from-sweep {sweep_dir}: differs from the sweep's configuration: {'; '.join(diff)}")
    rest = {"block": sweep.block} | {k: v for k, v in given.items() if k not in FROM_SWEEP}  # blocks as the sweep's
    return RunConfig(**rest, scenario=sweep.scenario, method=method, episodes=sweep.episodes, seed=seed,
                     switch_episode=switch, reading_set=sweep.reading_set, env_overrides=dict(sweep.env_overrides),
                     learner=dict(sweep.learner),
                     transfer=dict(sweep.transfer), resume_episode=at_episode, start_episode=at_episode,
                     stop_episode=at_episode + m, from_sweep=str(Path(sweep_dir).resolve()))


def write_node_checkpoints(cfg: RunConfig) -> None:
    """The nodes' checkpoint files of episode ``cfg.start_episode`` in ``<out>/checkpoints/`` (emptied first), from
    the sweep, written by the nodes' own checkpoint code: each child's node is built here (no session) from the
    config the launcher gives it, its learner row set to the sweep's, and asked to save. Nothing at episode 0:
    fresh nodes hold the sweep's initial state (both draw it keyed by seed and agent)."""
    import shutil
    from dataclasses import replace

    from agent_node.learner import BatchedLearner
    from agent_node.node import AgentNode, AgentNodeConfig
    from env_server.node import EnvServer
    from launch.run.launcher import Launcher
    from launch.sweep import state_file
    from launch.sweep.runner import kept_checkpoint

    sweep_dir, k, n = Path(cfg.from_sweep), cfg.start_episode, cfg.n_agents
    shutil.rmtree(Path(cfg.out) / "checkpoints", ignore_errors=True)
    if k == 0:
        return
    sweep = _sweep(sweep_dir)
    state = state_file.load(kept_checkpoint(sweep_dir, cfg.method, k))
    s = int(cfg.seed - sweep.seed)  # the seed's index: rows s*n .. s*n + n - 1
    for name, node_cfg in Launcher(cfg).node_configs():
        node_cfg = replace(node_cfg, resume_episode=0, out=None, record=None)  # built to save, not to run
        if isinstance(node_cfg, AgentNodeConfig):
            node = AgentNode(node_cfg)
            row = s * n + node_cfg.agent
            node.learner.load_state_dict(BatchedLearner.slice_state(state, row, row + 1))
        else:
            node = EnvServer(node_cfg)
            node.outcomes[:k] = np.load(sweep_dir / "outcomes" / f"{cfg.method}.npy", mmap_mode="r")[s, :k]
            node.evals.done = int((node.evals.after <= k).sum())  # evaluations before K: not played (zeros)
        node.log.setLevel(logging.WARNING)  # its "checkpoint after episode" line is not this process's
        node._save_checkpoint(k)
