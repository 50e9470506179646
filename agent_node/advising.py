"""The advice rules (docs/spec.md sections 3.2 and 3.4) as objects with one interface: ask, answer, adopt.

A rule acts on a :class:`~agent_node.learner.BatchedLearner`'s rows and state; its ``kind`` is also the
``kind`` of its queries on the wire (:data:`protocol.messages.ADVICE_KINDS`). Every call uses the state as it
stood at the end of step t - 1; what a step changes is staged in the learner and committed in ``end_step``.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from agent_node import transfer
from agent_node.decisions import Answers, Decision
from agent_node.rule_options import OptionOwner
from agent_node.visits import VisitCounts
from protocol.keyed_random import Purpose


class AdviceRule(OptionOwner):
    """Who asks, who answers and what the advisee executes (its TransferConfig fields: :class:`OptionOwner`)."""

    kind: str
    counts_visits = False  # the learner counts n(s) of every state it acts in
    grows = {"advice_query": (1.0, "one get per asking agent"), "advice_reply": (2.0, "Eq. 18: p_ask n p_ans (n-1)")}

    def ask(self, lr: Any, obs: np.ndarray, active: np.ndarray, episode: int, step: int) -> np.ndarray:
        """(B,) bool: the learner queries the others this step."""
        raise NotImplementedError

    def answer(self, lr: Any, q: np.ndarray, action: np.ndarray, obs: np.ndarray, mask: np.ndarray,
               successes: np.ndarray, significance: np.ndarray, advisee: np.ndarray, valid: np.ndarray,
               rows: np.ndarray, episode: int, step: int) -> Answers:
        """Answers of rows ``rows`` to queries about ``obs`` (their Q ``q`` and greedy ``action`` given)."""
        raise NotImplementedError

    def adopt(self, lr: Any, decision: Decision, obs: np.ndarray, mask: np.ndarray, answers: Answers, mutate: bool,
              episode: int, step: int) -> np.ndarray:
        """The executed action (B,) from the answers gathered per advisee (B, K), K ordered by advisor id."""
        raise NotImplementedError


class KTAdvice(AdviceRule):
    """Eq. 14-15 (eTL and KT-Hybrid's Boosting phase): answer when ``l_i < l_j`` and ``h_i < h_j``, adopt the
    best ranked answer; eTL mutates an adopted advice."""

    kind = "kt"
    options = ("ask_prob",)
    applies_to = "the KT advice rules"
    readings = ("ask_prob", "etl_mutation")

    def ask(self, lr, obs, active, episode, step):
        p = lr.transfer_cfg.ask_prob  # --ask-prob, a keyed draw per acting agent and step (default 1: always)
        if p >= 1.0:
            return active.copy()
        return active & (lr.draw(Purpose.ASK, episode, step, 1)[:, 0] < p)

    def answer(self, lr, q, action, obs, mask, successes, significance, advisee, valid, rows, episode, step):
        q_a = q[np.arange(len(action)), action].astype(np.float64)
        h_j = transfer.advisor_significance(q_a, lr.max_q[rows])
        gives = valid & transfer.advice_qualifies(successes, significance, lr.successes[rows], h_j)
        return Answers(gives, action, lr.successes[rows], h_j)

    def adopt(self, lr, decision, obs, mask, answers, mutate, episode, step):
        u = lr.draw(Purpose.MUTATION, episode, step, 2) if mutate else None
        if (compiled := lr.compiled_step) is not None:  # the same, row by row in one call
            executed = np.empty(len(decision.action), np.int64)
            c = np.ascontiguousarray
            compiled.kt_adopt(c(answers.gives, bool), c(answers.action, np.int64), c(answers.successes, np.int64),
                              c(answers.significance, np.float64), c(decision.action, np.int64), c(mask, bool),
                              None if u is None else c(u, np.float64),
                              lr.transfer_cfg.etl_mutation, executed)
            return executed
        best = transfer.rank_advice(answers.gives, answers.successes, answers.significance)
        adopted = best >= 0
        advised = np.take_along_axis(answers.action, np.maximum(best, 0)[:, None], axis=1)[:, 0]
        executed = np.where(adopted, advised, decision.action)
        if mutate:
            executed = transfer.mutate_advice(executed, adopted, mask, u, lr.transfer_cfg.etl_mutation)
        return executed


class AdHocAdvice(AdviceRule):
    """AdHocTD / AdHocVisit (3.4): ask with P_ask by n(s), answer with P_give while the give budget lasts, adopt
    the majority answer while the ask budget lasts; at most one advice per state and episode."""

    counts_visits = True
    parameters = ("adhoc_v_ask", "adhoc_v_give_visit", "adhoc_v_give_td", "adhoc_ask_budget", "adhoc_give_budget")

    def __init__(self, kind: str, give_probability: Callable[[Any, np.ndarray, np.ndarray, np.ndarray], np.ndarray]):
        self.kind, self._give_probability = kind, give_probability

    def ask(self, lr, obs, active, episode, step):
        keys = lr.state_keys(obs)
        fresh = np.array([k not in adv for k, adv in zip(keys, lr.advised)], dtype=bool)
        p = transfer.adhoc_ask_probability(lr.visits.get(keys), lr.transfer_cfg.adhoc_v_ask)
        u = lr.draw(Purpose.ASK, episode, step, 1)[:, 0]
        return active & fresh & (lr.ask_budget > 0) & (u < p)

    def answer(self, lr, q, action, obs, mask, successes, significance, advisee, valid, rows, episode, step):
        visits = lr.visits.get(VisitCounts.keys(obs), rows)
        p = self._give_probability(lr.transfer_cfg, visits, q, mask)
        u = lr.draw(Purpose.GIVE, episode, step, lr.n_agents)[rows, np.asarray(advisee, dtype=np.int64)]
        gives = valid & (lr.give_budget[rows] > 0) & (u < p)
        lr.stage_given(rows, gives)
        zeros = np.zeros(len(action))
        return Answers(gives, action, zeros.astype(np.int64), zeros)

    def adopt(self, lr, decision, obs, mask, answers, mutate, episode, step):
        best_action = transfer.majority_vote(answers.action, answers.gives)
        adopted = best_action >= 0
        lr.ask_budget -= adopted
        keys = lr.state_keys(obs)
        for b in np.flatnonzero(adopted):
            lr.advised[b].add(keys[b])
        return np.where(adopted, best_action, decision.action)


ADHOC_TD = AdHocAdvice("adhoc-td", lambda tc, visits, q, mask: transfer.adhoc_td_give_probability(
    visits, q, mask, tc.adhoc_v_give_td))
ADHOC_VISIT = AdHocAdvice("adhoc-visit", lambda tc, visits, q, mask: transfer.adhoc_visit_give_probability(
    visits, tc.adhoc_v_give_visit))

#: kind -> rule: every advice rule there is.
ADVICE_RULES: dict[str, AdviceRule] = {r.kind: r for r in (KTAdvice(), ADHOC_TD, ADHOC_VISIT)}


def advice_rule(kind: str) -> AdviceRule:
    """The rule of ``kind``; ValueError for an unknown one."""
    try:
        return ADVICE_RULES[kind]
    except KeyError:
        raise ValueError(f"unknown advice kind {kind!r}") from None
