"""The experience-sharing rules (docs/spec.md sections 3.1 and 3.5) as objects with one interface: decide.

A rule decides, per acting row of a :class:`~agent_node.learner.BatchedLearner`, whether the step's own
transition is broadcast to every other agent, which puts it into its replay buffer. ``after_transition``
says when the decision is known: before the action is sent (it uses only the end-of-step-(t - 1) state and
the executed action's Q), or once the transition is complete (reward and next observation in).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agent_node import transfer
from agent_node.replay import Transitions
from agent_node.rule_options import OptionOwner


class SharingRule(OptionOwner):
    """Which own experiences a learner broadcasts (its TransferConfig fields: :class:`OptionOwner`)."""

    name: str
    after_transition = False
    grows = {"experience": (1.0, "Eq. 17: n broadcasts per step")}

    def state(self, batch: int, cfg: Any) -> dict[str, np.ndarray]:
        """The rule's own (batch, ...) arrays, kept by the learner and saved in its checkpoints."""
        return {}

    def decide(self, lr: Any, q_executed: np.ndarray, own: Transitions | None, acted: np.ndarray,
               episode: int) -> np.ndarray:
        """(B,) bool: broadcast row b's transition ``own`` of this step (``q_executed``: Q of its executed action)."""
        raise NotImplementedError


class QTrigger(SharingRule):
    """Eq. 11-13 (MeTL-ES, KT-Hybrid's Igniting phase): share when ``f(Q_i, tau_i) > Qbar_-i``; tau
    (--tau-unit) counts the learner's updates, or the episodes before this one."""

    name = "q-trigger"
    readings = ("tau_unit", "share_a", "share_b", "scale_form")

    def decide(self, lr, q_executed, own, acted, episode):
        tau = lr.tau if lr.transfer_cfg.tau_unit == "updates" else np.full(len(lr.tau), episode, np.int64)
        return acted & transfer.share_trigger(q_executed, tau, lr.q_slots, lr.transfer_cfg)


class SelectiveSharing(SharingRule):
    """SUPER (docs/spec.md section 3.5): each row keeps |TD error| of its latest --super-window own transitions,
    this one included, and shares a transition whose |TD error| is above the (1 - --super-bandwidth) quantile of
    that window (bandwidth 1: every transition)."""

    name = "super"
    options = ("super_bandwidth", "super_window")
    readings = ("super_bandwidth", "super_window")
    applies_to = "SUPER's selective sharing"
    grows = {"experience": (1.0, "Eq. 17's form: a share B of n agents' transitions per step")}
    after_transition = True

    def state(self, batch, cfg):
        return {"td": np.zeros((batch, cfg.super_window), np.float64), "seen": np.zeros(batch, np.int64)}

    def decide(self, lr, q_executed, own, acted, episode):
        cfg, window, seen = lr.transfer_cfg, lr.rule_state["super.td"], lr.rule_state["super.seen"]
        rows = np.flatnonzero(acted)
        shared = np.zeros(len(acted), dtype=bool)
        if rows.size == 0:
            return shared
        td = np.abs(lr.td_errors(own, q_executed))[rows]
        window[rows, seen[rows] % cfg.super_window] = td
        seen[rows] += 1
        threshold = window_quantile(window[rows], np.minimum(seen[rows], cfg.super_window), 1.0 - cfg.super_bandwidth)
        shared[rows] = (td > threshold) | (cfg.super_bandwidth >= 1.0)
        return shared


def window_quantile(window: np.ndarray, filled: np.ndarray, p: float) -> np.ndarray:
    """The ``p`` quantile of the first ``filled[k]`` entries of each row k of ``window`` (k, W), by linear
    interpolation between order statistics (numpy's default ``percentile`` method: position (m - 1) p of m)."""
    width = window.shape[1]
    ordered = np.sort(np.where(np.arange(width) < filled[:, None], window, np.inf), axis=1)
    pos = (filled - 1) * p
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, filled - 1)
    k = np.arange(len(filled))
    a, b = ordered[k, lo], ordered[k, hi]
    return a + (b - a) * (pos - lo)


#: name -> rule: every sharing rule there is.
SHARING_RULES: dict[str, SharingRule] = {r.name: r for r in (QTrigger(), SelectiveSharing())}


def sharing_rule(name: str) -> SharingRule:
    """The rule ``name``; ValueError for an unknown one."""
    try:
        return SHARING_RULES[name]
    except KeyError:
        raise ValueError(f"unknown sharing rule {name!r}") from None
