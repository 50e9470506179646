"""The configuration of one ``kth run``: checked before any process starts, saved as ``run_config.json``."""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from agent_node.config import LearnerConfig, TransferConfig, check_together, readings
from agent_node.methods import (METHOD_NAMES, check_auto_options, check_transfer_options, make_method,
                                switch_episode_option)
from env_server.mnt_core import scenario_config, scenario_option
from launch import reading_sets
from protocol import evaluation
from protocol.keys import agent_name, check_run_id
from protocol.node_cli import (checkpoint_every_option, query_timeout_option, run_id_option, seed_option,
                               step_timeout_option, zenoh_config_option)
from protocol.options import check, option
from protocol.run_files import checkpoint_files, latest_complete
from protocol.session import SessionError, check_can_listen, check_endpoint, default_listen, load_config_file

RUN_CONFIG = "run_config.json"  # written before any child starts; what --resume reads


class ConfigError(ValueError):
    """A configuration that must fail before any child starts."""


@dataclass(kw_only=True)
class RunConfig:
    """Every option of ``kth run`` (the fields with ``cli=False`` are state, not options)."""

    scenario: str = scenario_option()
    method: str = option("metl-es", f"the transfer method: {', '.join(METHOD_NAMES)}")
    episodes: int = option(3000, "training episodes", min=1)
    seed: int = seed_option()
    out: Path | None = option(None, "run directory (required unless --resume)", default_text="none")
    switch_episode: int | str | None = switch_episode_option()
    run_id: str | None = run_id_option(None, "from the config and time")
    listen: str | None = option(None, "the env server's (the router's) endpoint", metavar="ENDPOINT",
                                default_text="tcp/127.0.0.1:<a free port>")
    force: bool = option(False, "overwrite a previous run in --out")
    query_timeout: float = query_timeout_option()
    step_timeout: float = step_timeout_option()
    block: int = option(100, "episodes per metrics block", min=1)
    progress: bool = option(True, "no progress bar")
    progress_timeout: float = option(600.0, "fail when no episode finishes for this many seconds", above=0)
    record: bool = option(True, "do not record the messages to record/<name>.mcap (read a record with kth replay)")
    checkpoint_every: int | None = checkpoint_every_option()
    eval_every: int | None = evaluation.every_option()
    eval_episodes: int | None = evaluation.episodes_option()
    zenoh_config: str | None = zenoh_config_option()
    tensorboard: str | None = option(None, "write each block's scalars to DIR/<method> (the success as the block ends, "
                                     "the messages at the run's end), for tensorboard --logdir DIR (the tensorboard "
                                     "extra)", metavar="DIR", default_text="none")
    listen_auto: bool = option(False, "--listen was not given: a resumed run takes a new free port", cli=False)
    resume_episode: int = option(0, "this invocation starts here, from checkpoints/ (kth run --resume)", cli=False)
    start_episode: int = option(0, "the run's first episode (K of kth run --from-sweep; its results count from here)",
                                cli=False)
    stop_episode: int | None = option(None, "the run stops before this episode (None: episodes)", cli=False)
    from_sweep: str | None = option(None, "the sweep directory the run started from (kth run --from-sweep)", cli=False)
    reading_set: str = reading_sets.option_field()
    env_overrides: dict = option(help="MNTConfig fields over the scenario's", cli=False, factory=dict)
    learner: dict = option(help="LearnerConfig fields", cli=False, factory=dict)
    transfer: dict = option(help="TransferConfig fields", cli=False, factory=dict)
    #: extra arguments per child name, for tests and experiments (e.g. {"agent_1": ["--step-timeout", "5"]})
    extra_args: dict[str, list[str]] = option(help="extra arguments per child", cli=False, factory=dict)

    def __post_init__(self) -> None:
        reading_sets.fill(self)  # the set's readings written out, under any option given

    def validate(self) -> None:
        """Raise :class:`ConfigError` for anything that would make a child fail at start."""
        if self.out is None:
            raise ConfigError("--out DIR is required (or --resume DIR)")
        try:
            scenario_config(self.scenario, **self.env_overrides)
            check_together(LearnerConfig(**self.learner), TransferConfig(**self.transfer))
            check(self)
            evaluation.check_options(self.eval_every, self.eval_episodes)
        except (TypeError, ValueError) as exc:
            raise ConfigError(str(exc)) from None
        try:
            method = make_method(self.method, self.episodes, self.switch_episode)
            check_auto_options(self.switch_episode, self.transfer)
            check_transfer_options([self.method], reading_sets.beyond(self.reading_set, self.transfer))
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
        out = Path(self.out)
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} exists and is not a directory")
        resuming = self.resume_episode > self.start_episode or (self.resume_episode and not self.from_sweep)
        if self.end <= self.resume_episode:
            raise ConfigError(f"nothing to play: the run stops before episode {self.end}, it starts at "
                              f"{self.resume_episode}")
        if not (self.force or resuming) and any(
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

    def readings(self) -> dict:
        """The readings of docs/spec.md this run makes, defaults included (run_config.json and summary.json)."""
        return readings(scenario_config(self.scenario, **self.env_overrides), LearnerConfig(**self.learner),
                        TransferConfig(**self.transfer))

    @property
    def connect(self) -> str:
        """The endpoint children connect to (a wildcard listen address is reached on loopback)."""
        proto, rest = self.listen.split("/", 1)
        host, port = rest.rsplit(":", 1)
        if host in ("0.0.0.0", "[::]"):
            host = "127.0.0.1"
        return f"{proto}/{host}:{port}"

    @property
    def end(self) -> int:
        """The episode the run stops before."""
        return self.episodes if self.stop_episode is None else self.stop_episode

    @property
    def n_agents(self) -> int:
        return scenario_config(self.scenario, **self.env_overrides).n_agents
