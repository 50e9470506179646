"""The option groups ``kth sweep`` and ``kth run`` share: the environment, the learner and the transfer rules.

Each group is generated from its config dataclass (:mod:`protocol.options`); an option not given is left
out of the namespace, so that only what the user set becomes an override and travels to the nodes as
the ``--env-overrides`` / ``--learner`` / ``--transfer`` JSON objects.
"""

from __future__ import annotations

import argparse
import sys

from agent_node.config import LearnerConfig, TransferConfig
from env_server.mnt_core import MNTConfig
from protocol.options import add_options, given

#: (title, dataclass) of each group, in --help order.
GROUPS = (("environment (over the scenario's)", MNTConfig),
          ("shared learner (the same for every method)", LearnerConfig),
          ("transfer rules", TransferConfig))


def add_override_options(parser: argparse.ArgumentParser) -> None:
    """Add the three groups to ``parser``."""
    for title, cls in GROUPS:
        add_options(parser.add_argument_group(title), cls, suppress=True)


def collect_overrides(args: argparse.Namespace) -> tuple[dict, dict, dict]:
    """(env overrides, learner fields, transfer fields) given on the command line."""
    return tuple(given(args, cls) for _, cls in GROUPS)


def say_replaced(args: argparse.Namespace, prog: str) -> None:
    """On stderr, each option given that replaces a value of the ``--reading-set`` (the option wins)."""
    from launch import reading_sets

    env, learner, transfer = collect_overrides(args)
    name = getattr(args, "reading_set", reading_sets.DEFAULT)
    for line in reading_sets.replaced(name, {"env_overrides": env, "learner": learner, "transfer": transfer}):
        print(f"{prog}: note: {line}", file=sys.stderr)
