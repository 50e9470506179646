"""KT-Hybrid's automatic switch (``--switch-episode auto``, docs/spec.md section 3.6): this project's extension.

Each agent chooses the first episode of its own Boosting phase from what it observes itself: whether it reached
the target in each episode it played (the ``l`` of Eq. 14, episode by episode). After every episode a rule reads
that episode's outcome and says whether to switch; the agent plays the Boosting phase from the next episode on, for
good. Agents switch one by one: nothing is sent to agree on a common episode, and nothing an agent could not know in
a deployed run is read. The rules keep their state per row of the learner (``rule_state["switch.*"]``: saved in
checkpoints), so the sweep engine and an agent node run the same code on the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agent_node.rule_options import OptionOwner

#: The TransferConfig fields of the automatic switch: options of ``--switch-episode auto`` only.
AUTO_OPTIONS = ("switch_rule", "switch_delta", "switch_lambda", "switch_window", "switch_gain")
_PREFIX = "switch."


class SwitchRule(OptionOwner):
    """When an agent leaves the Igniting phase, from its own success per episode."""

    name: str

    def state(self, batch: int) -> dict[str, np.ndarray]:
        """The rule's own (batch,) arrays."""
        raise NotImplementedError

    def alarm(self, st: dict[str, np.ndarray], cfg: Any, success: np.ndarray) -> np.ndarray:
        """(B,) bool: switch after this episode, whose outcome is ``success`` (B,) 0/1; updates ``st``."""
        raise NotImplementedError


class PageHinkley(SwitchRule):
    """Page-Hinkley's test for a rise of the mean success: ``m_T = sum_t (x_t - mean_t - delta)``, the running mean
    ``mean_t`` of ``x_1 .. x_t``; switch when ``m_T - min_t m_t > lambda`` (``--switch-delta``,
    ``--switch-lambda``): the agent's success has risen clearly above what it was, it has something to share in
    advice and something to learn from it."""

    name = "page-hinkley"

    def state(self, batch):
        return {k: np.zeros(batch, np.float64) for k in ("count", "mean", "cum", "low")}

    def alarm(self, st, cfg, success):
        st["count"] += 1
        st["mean"] += (success - st["mean"]) / st["count"]
        st["cum"] += success - st["mean"] - cfg.switch_delta
        np.minimum(st["low"], st["cum"], out=st["low"])
        return st["cum"] - st["low"] > cfg.switch_lambda


class Plateau(SwitchRule):
    """A plateau of the success rate: over consecutive windows of ``--switch-window`` episodes, switch at the end of
    the first window whose success rate is not ``--switch-gain`` above the window before (learning from shared
    experience has stopped paying)."""

    name = "plateau"

    def state(self, batch):
        return {"played": np.zeros(batch, np.int64), "hits": np.zeros(batch, np.int64),
                "previous": np.full(batch, -1.0, np.float64)}

    def alarm(self, st, cfg, success):
        st["played"] += 1
        st["hits"] += success.astype(np.int64)
        full = st["played"] == cfg.switch_window
        rate = st["hits"] / cfg.switch_window
        out = full & (st["previous"] >= 0) & (rate < st["previous"] + cfg.switch_gain)
        st["previous"] = np.where(full, rate, st["previous"])
        st["played"][full] = 0
        st["hits"][full] = 0
        return out


#: name -> rule: every automatic switch rule there is (``--switch-rule``).
SWITCH_RULES: dict[str, SwitchRule] = {r.name: r for r in (PageHinkley(), Plateau())}


def initial_state(rule: SwitchRule, batch: int) -> dict[str, np.ndarray]:
    """The learner's ``rule_state`` entries of the switch: the rule's arrays, the successes counted so far
    (``seen``) and each row's first Boosting episode (``episode``, -1 while it has not switched)."""
    st = {"episode": np.full(batch, -1, np.int64), "seen": np.zeros(batch, np.int64)} | rule.state(batch)
    return {_PREFIX + k: v for k, v in st.items()}


def boosting(rule_state: dict[str, np.ndarray], episode: int) -> np.ndarray:
    """(B,) bool: the rows that play ``episode`` in the Boosting phase."""
    first = rule_state[_PREFIX + "episode"]
    return (first >= 0) & (first <= episode)


def switch_episodes(rule_state: dict[str, np.ndarray]) -> np.ndarray:
    """(B,) int64: each row's first Boosting episode, -1 where it has not switched."""
    return rule_state[_PREFIX + "episode"].copy()


def end_episode(rule: SwitchRule, lr: Any, episode: int) -> None:
    """After ``episode`` (0-based) of learner ``lr``: its rows that have not switched yet feed the episode's
    success (the rise of ``lr.successes``) to ``rule``, and those it alarms play the Boosting phase from
    ``episode + 1`` on."""
    st = {k[len(_PREFIX):]: v for k, v in lr.rule_state.items() if k.startswith(_PREFIX)}
    success = (lr.successes - st["seen"]).astype(np.float64)
    st["seen"][:] = lr.successes
    waiting = st["episode"] < 0
    rows = np.flatnonzero(waiting)
    if rows.size == 0:
        return
    sub = {k: v[rows] for k, v in st.items() if k not in ("episode", "seen")}
    alarm = rule.alarm(sub, lr.transfer_cfg, success[rows])
    for k, v in sub.items():
        st[k][rows] = v
    st["episode"][rows[alarm]] = episode + 1
