"""The env server's greedy evaluation episodes (:mod:`protocol.evaluation`; protocol/README.md, "A run").

After training episodes K, 2K, ... the env server plays M episodes on the evaluation layouts
0 .. M - 1. In every step it sends an :class:`~protocol.messages.EvalObservation` to each active
agent only (an agent that is done learns nothing from the episode) and waits for every one's
:class:`~protocol.messages.EvalAction` before it steps the field, so no evaluation message is still
on its way when training goes on. No ``state`` or ``progress`` is published for these episodes.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from env_server.mnt_core import MNTBatch
from protocol import evaluation
from protocol import messages as m
from protocol.keys import Keys


class Evaluator:
    """The evaluation points of one run and the outcomes of their episodes."""

    def __init__(self, every: int | None, episodes: int | None, n_training: int, n: int, keys: Keys) -> None:
        self.every, self.episodes = every, episodes or 0
        self.after = np.array(evaluation.points(n_training, every), dtype=np.int64)
        self.outcomes = np.zeros((len(self.after), self.episodes, n), dtype=np.int8)
        self.done = 0  # evaluation points played
        self.obs_keys = [keys.eval_obs(i) for i in range(n)] if every else []

    def follows(self, episodes_done: int) -> bool:
        """An evaluation comes after the first ``episodes_done`` training episodes."""
        return evaluation.follows(episodes_done, self.every)

    def play(self, env: MNTBatch, seed: int, after: int, put: Callable[[str, m.Message], None],
             wait_actions: Callable[[tuple, np.ndarray], dict[int, m.Message]]) -> None:
        """The M episodes after the first ``after`` training episodes; ``wait_actions(step_key, active)``."""
        n = self.outcomes.shape[2]
        for j in range(self.episodes):
            env.reset([seed], j, evaluation.LAYOUT_PURPOSE)
            step = 0
            while not env.field_done[0]:
                obs, mask, active = env.observe()[0], env.action_mask()[0], env.active[0].copy()
                for i in np.flatnonzero(active):
                    put(self.obs_keys[i], m.EvalObservation(after, j, step, int(i), obs[i], mask[i]))
                act = np.full((1, n), 2, dtype=np.int64)  # (an agent that is done does not move)
                for i, a in wait_actions(("eval", after, j, step), active).items():
                    act[0, i] = a.action
                env.step(act)
                step += 1
            self.outcomes[self.done, j] = env.status[0]
        self.done += 1

    def state(self) -> dict[str, np.ndarray]:
        """The evaluations so far, for a checkpoint."""
        return {"eval_outcomes": self.outcomes[: self.done]}

    def restore(self, state: dict, episodes_done: int) -> None:
        """The evaluations of a checkpoint taken after ``episodes_done`` training episodes."""
        self.done = int((self.after <= episodes_done).sum())
        self.outcomes[: self.done] = state["eval_outcomes"]  # another shape: ValueError

    def arrays(self) -> dict[str, np.ndarray]:
        """``eval_after`` (P,) and ``eval_outcomes`` (P, M, n) of the points played, for ``episodes.npz``."""
        return {"eval_after": self.after[: self.done], "eval_outcomes": self.outcomes[: self.done]}


def step_text(step_key: tuple) -> str:
    """``episode E step T``, or ``evaluation episode J step T after A episodes``."""
    if step_key[0] == "eval":
        return f"evaluation episode {step_key[2]} step {step_key[3]} after {step_key[1]} episodes"
    return f"episode {step_key[0]} step {step_key[1]}"
