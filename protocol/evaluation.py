"""Greedy evaluation's schedule, the same in both runtimes (``kth sweep`` and ``kth run``).

With ``--eval-every K --eval-episodes M``, after training episodes K, 2K, ... (counted from 1) come
M greedy episodes: epsilon 0, no learning, no transfer, no change of any learner state. Their
layouts are keyed by (seed, evaluation episode j = 0 .. M - 1) with their own purpose
(``Purpose.EVAL_LAYOUT``), so every method and every evaluation point plays the same M fields.
"""

from __future__ import annotations

from protocol.keyed_random import Purpose
from protocol.options import option

LAYOUT_PURPOSE = Purpose.EVAL_LAYOUT


def every_option():
    """``--eval-every K`` (kth sweep, kth run and the env server)."""
    return option(None, "after every K training episodes, play --eval-episodes greedy episodes (epsilon 0, no "
                        "learning, no transfer) on layouts of their own, the same for every method and point",
                  min=1, metavar="K", default_text="no evaluation")


def episodes_option():
    """``--eval-episodes M``."""
    return option(None, "greedy episodes per evaluation (needs --eval-every)", min=1, metavar="M",
                  default_text="none")


def final_option():
    """``--eval-final F`` (kth sweep): the evaluation after the last training episode plays F episodes."""
    return option(None, "greedy episodes of the evaluation after the last training episode, on layouts 0 .. F - 1 "
                        "(the first M are those of every other point); needs --eval-every dividing --episodes",
                  min=1, metavar="F", default_text="--eval-episodes")


def check_options(every: int | None, episodes: int | None) -> None:
    """ValueError unless both are given or neither (their bounds are the options' own, checked with them)."""
    if (every is None) != (episodes is None):
        given, missing = ("--eval-every", "--eval-episodes") if episodes is None else ("--eval-episodes", "--eval-every")
        raise ValueError(f"{given} needs {missing}")


def size(done: int, n_episodes: int, episodes: int, final: int | None) -> int:
    """The greedy episodes of the evaluation after the first ``done`` of ``n_episodes`` training episodes."""
    return final if final is not None and done == n_episodes else episodes


def follows(done: int, every: int | None) -> bool:
    """An evaluation comes after the first ``done`` training episodes."""
    return every is not None and done > 0 and done % every == 0


def points(n_episodes: int, every: int | None) -> list[int]:
    """The training episode counts evaluations follow: every, 2 every, ... up to ``n_episodes``."""
    return [] if every is None else list(range(every, n_episodes + 1, every))
