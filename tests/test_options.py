"""Options as dataclass fields: generated parsers, one default shown per option, bounds, and the argv round trip."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from agent_node.config import LearnerConfig, TransferConfig
from agent_node.node import AgentNodeConfig, build_parser as agent_parser
from env_server.node import EnvServerConfig, build_parser as env_parser
from launch.cli import build_parser
from protocol.options import given, to_argv


def _help(*argv: str) -> str:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[argv[0]].format_help()


def _entries(text: str) -> dict[str, str]:
    """--flag -> its help text, from argparse's help layout."""
    out, flag = {}, None
    for line in text.splitlines():
        m = re.match(r"^  (--[\w-]+)(?: [^ ]+)?(?:\s{2,}(.*))?$", line)
        if m:
            flag = m.group(1)
            out[flag] = m.group(2) or ""
        elif flag and line.startswith(" " * 10):
            out[flag] += " " + line.strip()
        else:
            flag = None
    return out


@pytest.mark.parametrize("command", ["sweep", "run"])
def test_every_option_has_help_and_one_default(command):
    entries = _entries(_help(command))
    assert {"--episodes", "--seed", "--lr", "--switch-episode", "--no-progress"} <= set(entries)
    for flag, text in entries.items():
        assert text.strip(), f"{flag} has no help"
        assert text.count("(default:") <= 1, f"{flag}: {text}"
    assert "(default: 10% of --episodes)" in entries["--switch-episode"]
    assert "(default: 0.5)" in entries["--lr"]


def test_node_parsers_round_trip():
    cfg = AgentNodeConfig(agent=2, method="kt-hybrid", episodes=7, seed=3, run_id="r1", switch_episode=0,
                          connect=["tcp/127.0.0.1:7447"], learner={"lr": 0.25}, transfer={"etl_mutation": 0.0},
                          env_overrides={"max_steps": 9}, query_timeout=2.5, record=Path("/tmp/a.mcap"))
    back = AgentNodeConfig(**given(agent_parser().parse_args(to_argv(cfg)), AgentNodeConfig))
    assert back == cfg
    env = EnvServerConfig(method="kt-hybrid", switch_episode=3, episodes=4, run_id="r1", listen=["tcp/127.0.0.1:7447"],
                          checkpoint_every=2, checkpoint_dir=Path("/tmp/c"), resume_episode=2)
    assert EnvServerConfig(**given(env_parser().parse_args(to_argv(env)), EnvServerConfig)) == env


@pytest.mark.parametrize("cls,kwargs,needle", [
    (LearnerConfig, {"lr": 0.0}, "--lr must be > 0, got 0"),
    (LearnerConfig, {"lr": float("inf")}, "--lr must be finite"),
    (LearnerConfig, {"gamma": 1.0}, "--gamma must be < 1"),
    (LearnerConfig, {"batch_size": 0}, "--batch-size must be >= 1"),
    (TransferConfig, {"etl_mutation": 1.5}, "--etl-mutation must be <= 1"),
    (TransferConfig, {"scale_form": "sigmoid"}, "--scale-form must be one of text, printed"),
])
def test_bounds_name_the_option(cls, kwargs, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        cls(**kwargs)
