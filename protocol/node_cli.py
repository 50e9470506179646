"""The options every node process shares, the shared run options, and the nodes' signal handling.

Options are dataclass fields (:mod:`protocol.options`); a node's parser is generated from its config
dataclass, a subclass of :class:`NodeOptions`, and the launcher writes a child's command line with
:func:`protocol.options.to_argv` from the same dataclass.
"""

from __future__ import annotations

import argparse
import signal
from dataclasses import dataclass
from pathlib import Path

from protocol.options import REQUIRED, add_options, option, options_of
from protocol.run_files import check_checkpoint_config
from protocol.stop_signals import STOP_SIGNALS, interrupt


# ----------------------------------------------------------- options shared by several configs
def run_id_option(default=REQUIRED, default_text: str | None = None):
    """The run's key namespace ``kth/<run-id>/``."""
    return option(default, "key namespace kth/<run-id>/ of the run", default_text=default_text)


def seed_option():
    """The seed of one run (every random draw is keyed by it)."""
    return option(0, "the run's seed: every random draw is keyed by (seed, agent, episode, step, purpose)", min=0)


def query_timeout_option():
    """Seconds an advisee waits for advice (kth run and the agent node)."""
    return option(10.0, "seconds an advisee waits for advice; an advisor that does not answer is skipped, counted",
                  above=0)


def step_timeout_option():
    """Seconds an agent node waits within a step (kth run and the agent node)."""
    return option(120.0, "seconds a node waits for an observation or for the experiences it announces", above=0)


def zenoh_config_option():
    """A user Zenoh config file (TLS, authentication: docs/security.md)."""
    return option(None, "a Zenoh config file (JSON5) for the run's sessions, e.g. TLS and user/password "
                  "authentication (docs/security.md); mode, endpoints and scouting stay the command line's",
                  metavar="FILE")


def checkpoint_every_option():
    """Checkpoints after every K-th episode."""
    return option(None, "write the state (networks, replay buffer, counters) after every K-th episode, atomically; "
                  "the last two are kept", min=1, metavar="K", default_text="no checkpoints")


@dataclass(kw_only=True)
class NodeOptions:
    """The options every node takes, as the base of each node's config dataclass.

    A subclass has an ``episodes`` field and calls ``super().__post_init__()`` after its own checks.
    """

    listen: list[str] = option(help="listen on this endpoint as the run's router (peer mode), e.g. "
                               "tcp/127.0.0.1:7447", repeat=True, metavar="ENDPOINT", factory=list)
    connect: list[str] = option(help="connect to the run's router at this endpoint (client mode)", repeat=True,
                                metavar="ENDPOINT", factory=list)
    mode: str | None = option(None, "Zenoh mode", choices=("peer", "client"),
                              default_text="peer when --listen is given, else client")
    out: Path | None = option(None, "write this node's results here", default_text="nowhere")
    record: Path | None = option(None, "record every message this node sends and receives to this MCAP file",
                                 metavar="FILE.mcap", default_text="no record")
    zenoh_config: Path | None = zenoh_config_option()
    checkpoint_every: int | None = checkpoint_every_option()
    checkpoint_dir: Path | None = option(None, "where checkpoints go (and are resumed from)")
    resume_episode: int = option(0, "start at episode E from the checkpoint written after episode E - 1 in "
                                 "--checkpoint-dir", min=0, metavar="E")
    stop_episode: int | None = option(None, "end the run after episode E - 1 (the schedules still span --episodes: "
                                      "a piece of a longer run, e.g. kth run --from-sweep)", min=1, metavar="E",
                                      default_text="--episodes")
    env_overrides: dict = option(help="MNT fields over the scenario's, e.g. '{\"max_steps\": 20}' (as kth sweep "
                                 "--max-steps)", factory=dict)

    def __post_init__(self) -> None:
        check_checkpoint_config(self.checkpoint_every, self.checkpoint_dir, self.resume_episode, self.end)
        if self.end > self.episodes:
            raise ValueError(f"--stop-episode must be <= --episodes ({self.episodes}), got {self.end}")

    @property
    def end(self) -> int:
        """The episode this node stops before: ``stop_episode``, by default ``episodes``."""
        return self.episodes if self.stop_episode is None else self.stop_episode


def node_parser(cls, prog: str, description: str) -> argparse.ArgumentParser:
    """The parser of a node whose config dataclass is ``cls``: its own options first, then the shared ones."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    shared = {f.name for f in options_of(NodeOptions)}
    add_options(p, cls, exclude=shared)
    add_options(p.add_argument_group("session, checkpoints and overrides (every node)"), NodeOptions)
    return p


def stop_on_signals() -> None:
    """Turn Ctrl-C, SIGTERM (the launcher stopping a run) and SIGHUP (the terminal of a node started by hand closing)
    into KeyboardInterrupt, so that sessions and records close; also where SIGINT was inherited ignored."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, interrupt)
