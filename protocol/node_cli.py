"""Command-line options and signal handling that every node process shares."""

from __future__ import annotations

import argparse
import json
import signal
from dataclasses import dataclass, field, fields
from pathlib import Path

from protocol.run_files import check_checkpoint_config


@dataclass(kw_only=True)
class NodeOptions:
    """The options every node takes (the arguments below), as the base of each node's config dataclass.

    A subclass has an ``episodes`` field and calls ``super().__post_init__()`` after its own checks.
    """

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    mode: str | None = None
    out: Path | None = None
    record: Path | None = None  # MCAP file of every message this node sends and receives (protocol/recording.py)
    zenoh_config: Path | None = None  # a user Zenoh config file (TLS, authentication): protocol/session.py
    checkpoint_every: int | None = None  # write the state after every K-th episode to checkpoint_dir
    checkpoint_dir: Path | None = None
    resume_episode: int = 0  # start here, from the checkpoint taken after episode resume_episode - 1
    env_overrides: dict = field(default_factory=dict)  # MNTConfig fields over the scenario's

    def __post_init__(self) -> None:
        check_checkpoint_config(self.checkpoint_every, self.checkpoint_dir, self.resume_episode, self.episodes)


def node_options(args: argparse.Namespace) -> dict:
    """The :class:`NodeOptions` fields of a parsed command line, as keyword arguments."""
    return {f.name: getattr(args, f.name) for f in fields(NodeOptions)}


def add_session_args(p: argparse.ArgumentParser) -> None:
    """``--listen``, ``--connect``, ``--mode``, ``--zenoh-config`` and ``--record``: the same for every node."""
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen on this endpoint as the run's router (peer mode), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="connect to the run's router at this endpoint (client mode)")
    p.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode (default: peer when --listen is given, else client)")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="a Zenoh config file (JSON5) to start from, e.g. for TLS and user/password "
                        "authentication (docs/security.md); mode, endpoints and scouting stay the command line's")
    p.add_argument("--record", type=Path, default=None, metavar="FILE.mcap",
                   help="record every message this node sends and receives to this MCAP file")


def add_checkpoint_args(p: argparse.ArgumentParser) -> None:
    """``--checkpoint-every``, ``--checkpoint-dir`` and ``--resume-episode``: the same for every node."""
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="K",
                   help="write this node's state to --checkpoint-dir after every K-th episode")
    p.add_argument("--checkpoint-dir", type=Path, default=None, help="where checkpoints go (and are resumed from)")
    p.add_argument("--resume-episode", type=int, default=0, metavar="E",
                   help="start at episode E from the checkpoint written after episode E - 1 in --checkpoint-dir")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def stop_on_sigterm() -> None:
    """Turn SIGTERM (the launcher stopping a run) into KeyboardInterrupt, so that sessions and records close."""
    signal.signal(signal.SIGTERM, _interrupt)


def add_override_args(p: argparse.ArgumentParser, learner: bool = True) -> None:
    """``--env-overrides`` (and for agents ``--learner``, ``--transfer``): JSON objects of config fields."""
    p.add_argument("--env-overrides", type=json_object, default={}, metavar="JSON",
                   help='MNT overrides of the scenario, e.g. \'{"max_steps": 20}\' (as kth sweep --max-steps)')
    if learner:
        p.add_argument("--learner", type=json_object, default={}, metavar="JSON",
                       help='LearnerConfig fields, e.g. \'{"lr": 0.1}\'')
        p.add_argument("--transfer", type=json_object, default={}, metavar="JSON",
                       help='TransferConfig fields, e.g. \'{"etl_mutation": 0.2}\'')


def json_object(text: str) -> dict:
    """A JSON object from the command line (argparse type)."""
    try:
        value = json.loads(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value
