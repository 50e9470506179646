"""The configuration of one ``kth run``: checked before any process starts, saved as ``run_config.json``."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from agent_node.methods import make_method
from agent_node.transfer import TransferConfig
from env_server.mnt_core import scenario_config
from protocol.keys import agent_name, check_run_id
from protocol.run_files import checkpoint_files, latest_complete
from protocol.session import SessionError, check_can_listen, check_endpoint, default_listen, load_config_file

EXIT_FAILED, EXIT_CONFIG, EXIT_INTERRUPTED = 1, 2, 130
RUN_CONFIG = "run_config.json"  # written before any child starts; what --resume reads


class ConfigError(ValueError):
    """A configuration that must fail before any child starts."""


@dataclass
class RunConfig:
    scenario: str
    method: str
    episodes: int
    seed: int
    out: Path
    switch_episode: int | None = None
    run_id: str | None = None
    listen: str | None = None
    force: bool = False
    query_timeout: float = 10.0
    step_timeout: float = 120.0
    block: int = 100
    progress: bool = True
    progress_timeout: float = 600.0  # seconds without a finished episode before the run is declared stalled
    record: bool = True  # every child records its messages to record/<name>.mcap
    checkpoint_every: int | None = None  # every node writes its state to checkpoints/ after every K-th episode
    listen_auto: bool = False  # --listen was not given: a resumed run takes a new free port
    resume_episode: int = 0  # this invocation starts at this episode, from checkpoints/ (kth run --resume)
    env_overrides: dict = field(default_factory=dict)  # MNTConfig fields over the scenario's (as kth sweep)
    learner: dict = field(default_factory=dict)  # LearnerConfig fields (as kth sweep)
    transfer: dict = field(default_factory=dict)  # TransferConfig fields (as kth sweep)
    zenoh_config: str | None = None  # a user Zenoh config file for the router and every child (docs/security.md)
    #: extra arguments per child name, for tests and experiments (e.g. {"agent_1": ["--step-timeout", "5"]})
    extra_args: dict[str, list[str]] = field(default_factory=dict)

    def validate(self) -> None:
        """Raise :class:`ConfigError` for anything that would make a child fail at start."""
        try:
            scenario_config(self.scenario, **self.env_overrides)
            TransferConfig(**self.transfer)
            if self.learner:  # (importing the learner imports torch: only when there is something to check)
                from agent_node.learner import LearnerConfig

                LearnerConfig(**self.learner)
        except (TypeError, ValueError) as exc:
            raise ConfigError(str(exc)) from None
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        try:
            method = make_method(self.method, self.episodes, self.switch_episode)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self.switch_episode = method.switch_episode
        if self.run_id is None:
            self.run_id = f"{self.scenario}-{self.method}-s{self.seed}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        try:
            check_run_id(self.run_id)
            if self.listen is None:
                self.listen, self.listen_auto = default_listen(), True
            check_endpoint(self.listen)
            check_can_listen(self.listen)
            if self.zenoh_config is not None:
                load_config_file(self.zenoh_config)
        except (ValueError, SessionError) as exc:
            raise ConfigError(str(exc)) from None
        if self.block < 1:
            raise ConfigError(f"--block must be >= 1, got {self.block}")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            raise ConfigError(f"--checkpoint-every must be >= 1, got {self.checkpoint_every}")
        for name in ("query_timeout", "step_timeout", "progress_timeout"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be > 0")
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} exists and is not a directory")
        if not (self.force or self.resume_episode) and any(
                (out / f).exists() for f in ("summary.json", "env_results.json", "processes.json", RUN_CONFIG)):
            raise ConfigError(f"--out {out} holds a previous run; use --force to overwrite it or --resume {out} "
                              "to go on from its last checkpoint")
        if not (self.force or self.resume_episode) and out.is_dir() and any(out.iterdir()):
            raise ConfigError(f"--out {out} is not empty and holds no run; use another --out, or --force to write "
                              "into it")

    def to_json(self) -> dict:
        """The configuration as JSON (what ``run_config.json`` holds and ``--resume`` reads)."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}

    @classmethod
    def resume(cls, out: Path) -> "RunConfig":
        """The configuration of the run in ``out``, set to start at its last complete checkpoint."""
        out = Path(out)
        if not out.is_dir():
            raise ConfigError(f"--resume {out}: " + ("not a directory" if out.exists() else "no such directory"))
        if not (out / RUN_CONFIG).is_file():
            raise ConfigError(f"--resume {out}: not a kth run directory (no {RUN_CONFIG}; "
                              f"kth run --out {out} starts a new run)")
        try:
            saved = json.loads((out / RUN_CONFIG).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--resume {out}: {RUN_CONFIG} is unreadable ({type(exc).__name__}: {exc})") from None
        try:
            done = json.loads((out / "summary.json").read_text()).get("ok")
        except (OSError, ValueError):
            done = False
        if done:
            raise ConfigError(f"--resume {out}: the run is complete (summary.json says ok)")
        try:
            cfg = cls(**{k: v for k, v in saved.items() if k in cls.__dataclass_fields__})
        except TypeError as exc:
            raise ConfigError(f"--resume {out}: {RUN_CONFIG} does not hold a run configuration ({exc})") from None
        cfg.out = out
        if cfg.checkpoint_every is None:
            raise ConfigError(f"--resume {out}: the run was started without --checkpoint-every; nothing to resume")
        episode = latest_complete(out / "checkpoints", checkpoint_files(map(agent_name, range(cfg.n_agents))))
        if episode is None:
            raise ConfigError(f"--resume {out}: no complete checkpoint in {out / 'checkpoints'} (one is written after "
                              f"every {cfg.checkpoint_every} episodes)")
        cfg.resume_episode = episode
        if cfg.listen_auto:
            cfg.listen = None
        return cfg

    @property
    def connect(self) -> str:
        """The endpoint children connect to (a wildcard listen address is reached on loopback)."""
        proto, rest = self.listen.split("/", 1)
        host, port = rest.rsplit(":", 1)
        if host in ("0.0.0.0", "[::]"):
            host = "127.0.0.1"
        return f"{proto}/{host}:{port}"

    @property
    def n_agents(self) -> int:
        return scenario_config(self.scenario, **self.env_overrides).n_agents
