"""An agent node's side of greedy evaluation (protocol/README.md, "A run"; :mod:`protocol.evaluation`).

An :class:`~protocol.messages.EvalObservation` after training episode A - 1 is kept until the node
has ended that episode (it may overtake the episode's last ``obs``: they travel on different keys),
then answered with the greedy action of the online network over its mask: epsilon 0, no learner
call but the forward pass ``q_values``, no query, no broadcast, nothing counted but environment
traffic. The node needs no option for it: the env server decides when to evaluate.
"""

from __future__ import annotations

from typing import Any

from agent_node.policy import greedy
from agent_node.wiring import Wiring
from protocol import messages as m
from protocol.session import Sample


class Evaluator:
    """Answers the env server's evaluation steps once the training steps before them have ended."""

    def __init__(self, wire: Wiring, steps: Any, learner: Any) -> None:
        self.wire, self.steps, self.learner = wire, steps, learner
        self.kept: list[m.EvalObservation] = []  # at most one in order (the env server waits for each answer)

    def on_sample(self, item: Sample) -> None:
        wire = self.wire
        msg = wire.decode(m.EvalObservation, item.key, item.payload)
        if msg is None:
            return
        if msg.agent != wire.i:
            wire.traffic.reject("eval_obs", f"evaluation observation of agent_{msg.agent} on {item.key}")
        elif not wire.cursor[0] <= msg.after <= min(wire.cursor[0] + 1, wire.episodes):
            wire.traffic.reject("eval_obs", f"evaluation after {msg.after} episodes, out of reach from {wire.cursor}")
        else:
            self.kept.append(msg)

    def answer_ready(self) -> bool:
        """Answer (or drop, when the node is past it) the first kept evaluation step if it can be; False while
        it must wait for the training steps before it, or none is kept."""
        if not self.kept:
            return False
        ev, wire, steps = self.kept[0], self.wire, self.steps
        if steps.own is None and steps.ending is None and wire.cursor == (ev.after, 0):
            self.kept.pop(0)
            steps.progress()
            action = greedy(self.learner.q_values(ev.obs[None]), ev.mask[None])
            wire.put(wire.eval_act_key, m.EvalAction(ev.after, ev.episode, ev.step, wire.i, int(action[0])))
            return True
        if (ev.after, 0) < wire.cursor:
            self.kept.pop(0)
            wire.traffic.reject("eval_obs", f"evaluation after {ev.after} episodes; this node is at {wire.cursor}")
            return True
        return False
