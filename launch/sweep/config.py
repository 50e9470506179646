"""The configuration of a sweep, torch-free: its fields are the options of ``kth sweep`` (protocol/options.py)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from agent_node.config import LearnerConfig, TransferConfig, check_together, readings
from agent_node.methods import (METHOD_NAMES, PAPER_METHODS, check_auto_options, check_transfer_options, make_method,
                                spec_of, switch_episode_option, switching_methods)
from env_server.mnt_core import scenario_config, scenario_option
from launch import reading_sets
from protocol import evaluation
from protocol.options import check, option

DEFAULT_METHODS = PAPER_METHODS


def method_list(text: str) -> list[str]:
    """``--methods a,b,c`` as a list."""
    return [m.strip() for m in text.split(",") if m.strip()]


def episode_list(text: str) -> list[int]:
    """``--keep-checkpoints-at 0,1250,4500`` as a sorted list of distinct ints (argparse type)."""
    import argparse

    try:
        return sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated episode numbers, got {text!r}") from None


@dataclass
class SweepConfig:
    """Everything that determines a sweep's results (``config.json`` holds it)."""

    scenario: str = scenario_option()
    methods: list[str] = option(help=f"comma-separated, from {', '.join(METHOD_NAMES)}", parse=method_list,
                                factory=lambda: list(DEFAULT_METHODS))
    seeds: int = option(30, "number of independent runs", min=1)
    seed: int = option(0, "first seed; runs use seeds S .. S+seeds-1", min=0)
    episodes: int = option(100_000, "training episodes per run", min=1)
    switch_episode: int | str | None = switch_episode_option()
    block: int = option(100, "episodes per metrics block", min=1)
    eval_every: int | None = evaluation.every_option()
    eval_episodes: int | None = evaluation.episodes_option()
    eval_final: int | None = evaluation.final_option()
    keep_checkpoints_at: list[int] = option(
        help="keep the learners' state before episode K (a multiple of --block, below --episodes) as "
             "checkpoints/<method>.ep<K>.pt, for kth run --from-sweep", parse=episode_list, factory=list,
        metavar="K1,K2,...", default_text="none")
    reading_set: str = reading_sets.option_field()
    env_overrides: dict = option(help="MNT fields over the scenario's", cli=False, factory=dict)
    learner: dict = option(help="LearnerConfig fields", cli=False, factory=dict)
    transfer: dict = option(help="TransferConfig fields", cli=False, factory=dict)

    def __post_init__(self) -> None:
        reading_sets.fill(self)  # the set's readings written out, under any option given

    def validate(self) -> None:
        """Raise ValueError naming the first problem; builds every object once to check it."""
        scenario_config(self.scenario, **self.env_overrides)
        if not self.methods:
            raise ValueError("no method given")
        for m in self.methods:
            spec_of(m)
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"a method is listed twice: {self.methods}")
        check(self)
        evaluation.check_options(self.eval_every, self.eval_episodes)
        if self.eval_final is not None and (self.eval_every is None or self.episodes % self.eval_every):
            raise ValueError(f"--eval-final needs an evaluation after the last episode: --eval-every dividing "
                             f"--episodes {self.episodes}")
        for k in self.keep_checkpoints_at:
            if not 0 <= k < self.episodes or k % self.block:
                raise ValueError(f"--keep-checkpoints-at {k}: not a block start (a multiple of --block {self.block} "
                                 f"in 0 .. {self.episodes - 1})")
        if self.switch_episode is not None and not switching_methods(self.methods):
            raise ValueError(f"--switch-episode applies to a method with a phase switch "
                             f"({', '.join(switching_methods(METHOD_NAMES))}), and none is among the methods")
        check_together(LearnerConfig(**self.learner), TransferConfig(**self.transfer))
        check_auto_options(self.switch_episode, self.transfer)
        check_transfer_options(self.methods, reading_sets.beyond(self.reading_set, self.transfer))
        for m in self.methods:
            self.method(m)

    def method(self, name: str):
        """The method object, with a switch episode E defaulted to 10 % of the episodes and its Boosting readings."""
        return make_method(name, self.episodes, self.switch_episode if switching_methods([name]) else None,
                           TransferConfig(**self.transfer))

    def readings(self) -> dict:
        """The readings of docs/spec.md this sweep makes, defaults included (config.json and summary.json)."""
        return readings(scenario_config(self.scenario, **self.env_overrides), LearnerConfig(**self.learner),
                        TransferConfig(**self.transfer))

    @property
    def seed_list(self) -> np.ndarray:
        """Seeds S .. S + seeds - 1."""
        return np.arange(self.seed, self.seed + self.seeds)

    def to_json(self) -> dict:
        """Plain data, with the resolved switch episode."""
        d = asdict(self)
        for name in switching_methods(self.methods):
            d["switch_episode"] = self.method(name).switch_episode
        return d

    @staticmethod
    def from_json(d: dict) -> "SweepConfig":
        """Inverse of :meth:`to_json`."""
        return SweepConfig(**d)
