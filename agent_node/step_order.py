"""The order of a training step (docs/spec.md section 4), defined once; both runtimes follow it.

One step t of every acting agent, in :data:`STEP_ORDER`:

1. *decide*: its own epsilon-greedy choice (:meth:`BatchedLearner.decide`);
2. *ask*: with an advice rule, whether it queries the others;
3. *answer*: the others answer (by the state at the end of step t - 1);
4. *adopt*: the executed action from the answers;
5. *act* and 6. *observe*: the environment steps, giving the reward, the outcome and the next observation;
7. *share*: the sharing rule decides which own transitions are broadcast (a rule whose decision does not need the
   transition, ``after_transition`` False, knows it at *adopt* already: the same decision, made earlier);
8. *learn*: own transition first, then the received ones by sender id, one update (:meth:`BatchedLearner.end_step`).

The sweep engine runs the steps over all rows at once and wires *answer* and *share* through arrays; an agent node
runs them over one row and wires them through messages (queries and replies, experiences). The functions here are
the learner's side of each step, the same calls in both.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from agent_node.decisions import Answers, Decision
from agent_node.replay import Transitions

STEP_ORDER = ("decide", "ask", "answer", "adopt", "act", "observe", "share", "learn")


def decide_and_ask(learner: Any, phase: Any, obs: np.ndarray, mask: np.ndarray, active: np.ndarray, episode: int,
                   step: int, eps: float) -> tuple[Decision, np.ndarray | None]:
    """*decide* and *ask*: the own choice, and which rows query the others (None: the phase has no advice rule)."""
    decision = learner.decide(obs=obs, mask=mask, active=active, episode=episode, step=step, eps=eps)
    if phase.advice is None:
        return decision, None
    return decision, learner.ask(kind=phase.advice, obs=obs, active=_of(active, phase.advice_rows), episode=episode,
                                 step=step)


def _of(rows: np.ndarray, phase_rows: np.ndarray | None) -> np.ndarray:
    """``rows`` of a phase's rule, of only the rows whose phase has it (``phase_rows``; None: every row)."""
    return rows if phase_rows is None else rows & phase_rows


def adopt(learner: Any, phase: Any, decision: Decision, obs: np.ndarray, mask: np.ndarray, answers: Answers | None,
          episode: int, step: int) -> np.ndarray:
    """*adopt*: the executed action (B,); ``answers`` gathered per advisee (B, K), or None without advice (a row
    that did not ask has no answers and executes its own choice)."""
    if phase.advice is None:
        return decision.action
    return learner.adopt(kind=phase.advice, decision=decision, obs=obs, mask=mask, answers=answers,
                         mutate=phase.mutate, episode=episode, step=step)


def executed_q(phase: Any, decision: Decision, executed: np.ndarray) -> np.ndarray | None:
    """Q of the executed action from the forward pass that chose it (what a broadcast carries), when the phase
    shares."""
    if phase.share is None:
        return None
    return decision.q[np.arange(len(executed)), executed].astype(np.float64)


def share(learner: Any, phase: Any, q_exec: np.ndarray, acted: np.ndarray, episode: int,
          own: Transitions | None) -> np.ndarray:
    """*share*: (B,) bool, the rows that broadcast their transition ``own`` (None before *observe*, for a rule
    whose decision does not need it)."""
    return learner.share(q_executed=q_exec, acted=_of(acted, phase.share_rows), episode=episode, own=own,
                         rule=phase.share)


def learn(learner: Any, phase: Any, own: Transitions, acted: np.ndarray, incoming: list, reached_target: np.ndarray,
          obs: np.ndarray, episode: int, step: int) -> None:
    """*learn*: store own then received experiences (by sender id), update, and commit the step's staged state."""
    learner.end_step(phase=phase, own=own, acted=acted, incoming=incoming, reached_target=reached_target, obs=obs,
                     episode=episode, step=step)
