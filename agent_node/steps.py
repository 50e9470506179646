"""The step order of one agent node (docs/spec.md section 4): observations in, learner calls, experiences and actions out.

It makes exactly the learner calls that :meth:`launch.sweep.engine.SweepEngine.run_episode` makes
for its row, through the same functions of :mod:`agent_node.step_order` and with one-row arrays, so
that both runtimes give the same episodes. Step t of episode e, for this agent i (docs/spec.md section 4):

1. ``Observation(e, t)`` arrives. If t > 0 it ends step t - 1 first: it builds its own
   transition from the observation (reward, outcome, next observation and mask), publishes its
   experience if it decided to share it, waits until the experiences of step t - 1 that the
   observation's ``shared`` counts announce (each agent's count, relayed by the env server from its
   action) are in, then calls ``end_step`` with its own transition and the received ones by sender
   id. Only then may it answer queries for step t. With a sharing rule that decides after the
   transition, it calls ``share`` with its transition here and, if it acted, publishes its experience
   or a ``skip``; it waits for an ``exp`` or a ``skip`` from every other agent that acted
   (``Observation.acted``).
2. If the observation is final the episode is over. Otherwise it calls ``decide``; with an
   advice rule ``ask``, and when asking one Zenoh ``get`` on ``advice/*`` whose replies
   (one per qualifying advisor, on the advisor's own key) come back through a callback; the
   main thread keeps answering other agents' queries while it waits. Then ``adopt``, ``share``
   for a rule that decides before the transition (the broadcast count of step t is known now: it
   depends only on the end-of-(t-1) state), and the action with that count to the env server (active
   agents only; a done agent shares nothing).

Queries for a step this node has not reached (it has not ended the previous step yet) are kept
and answered as soon as it has: every answer of step t uses the state as it stood at the end
of step t - 1. All Zenoh callbacks only enqueue; the main thread does all the work.
"""

from __future__ import annotations

import time
from collections import defaultdict, deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from agent_node import step_order as order
from agent_node import switching
from agent_node.advice import Advisor, Asker
from agent_node.counters import KIND, Counters
from agent_node.wiring import Wiring
from protocol import messages as m
from protocol.constants import Outcome
from protocol.counters import cpu_s
from protocol.keys import agent_name
from protocol.session import Sample



@dataclass
class _Own:
    """This node's step in progress: decided, not yet ended."""

    episode: int
    step: int
    phase: object
    obs: np.ndarray  # (1, D)
    mask: np.ndarray  # (1, 5)
    active: np.ndarray  # (1,)
    decision: object = None
    executed: np.ndarray | None = None
    q_exec: np.ndarray | None = None  # (1,) float64, when the phase shares
    shared: int = 0

    @property
    def decides_late(self) -> bool:
        """The phase's sharing rule decides once the transition is complete (its decision goes out after the
        observation, as an ``exp`` or a ``skip``, not in the action)."""
        rule = self.phase.sharing_rule
        return rule is not None and rule.after_transition


class Steps:
    """Agent ``wire.i``'s steps: ends each step with the experiences it announces and decides the next.

    ``on_episode_end(episodes_done)`` is called after the learner ended an episode's last step.
    """

    def __init__(self, wire: Wiring, learner: Any, counters: Counters, asker: Asker, advisor: Advisor, method: Any,
                 n: int, episodes: int, learner_cfg: Any, terminal: tuple[int, ...],
                 on_episode_end: Callable[[int], None]) -> None:
        self.wire, self.learner, self.counters, self.asker, self.advisor = wire, learner, counters, asker, advisor
        self.method, self.n, self.i, self.episodes, self.learner_cfg = method, n, wire.i, episodes, learner_cfg
        self.terminal = terminal  # outcomes not bootstrapped from (--collision)
        self.on_episode_end = on_episode_end
        self.started = False  # the first observation came
        self.waiting_since = time.monotonic()  # when the node last got something it waited for
        self.observations: deque[m.Observation] = deque()
        self.own: _Own | None = None  # decided, waiting for the next observation
        self.ending: tuple[_Own, m.Observation, Any] | None = None  # next observation in, waiting for experiences
        self.experiences: dict[tuple[int, int], dict[int, list[m.Experience]]] = defaultdict(lambda: defaultdict(list))
        self.skips: dict[tuple[int, int], set[int]] = defaultdict(set)  # senders of a skip, by step

    def progress(self) -> None:
        """Something the node waited for came: its wait timers start again."""
        self.waiting_since = time.monotonic()

    def on_experience(self, item: Sample) -> None:
        """An ``exp`` or a ``skip`` (``item.tag``) of another agent: kept for the step it ends."""
        wire, kind = self.wire, item.tag
        msg = wire.decode(m.Experience if kind == "exp" else m.Skip, item.key, item.payload)
        if msg is None or not wire.sender_ok(kind, item.key, msg.sender):
            return
        k = (msg.episode, msg.step)
        if wire.out_of_reach(kind, msg.sender, k):
            return
        if k < wire.cursor:
            wire.traffic.reject(kind, f"{kind} of agent_{msg.sender} for a step already ended {k}")
        elif kind == "exp":
            self.experiences[k][msg.sender].append(msg)
        elif msg.sender in self.skips[k]:
            wire.traffic.reject(kind, f"second skip of agent_{msg.sender} for {k}")
        else:
            self.skips[k].add(msg.sender)

    def _announced(self, own: _Own, obs: m.Observation) -> list[int | None]:
        """Per agent j, the experiences of step t - 1 it announced (None: its announcement has not come yet):
        ``obs.shared[j]``, or with a rule that decides after the transition 1 for its ``exp``, 0 for its ``skip``
        (0 for an agent that did not act, and for this one)."""
        k = (own.episode, own.step)
        if not own.decides_late:
            return [0 if j == self.i else int(c) for j, c in enumerate(obs.shared.tolist())]
        exps, skips = self.experiences.get(k, {}), self.skips.get(k, ())
        return [0 if j == self.i or not acted else 1 if j in exps else 0 if j in skips else None
                for j, acted in enumerate(obs.acted.tolist())]

    def missing(self, own: _Own, obs: m.Observation) -> str:
        """What the end of step ``own`` waits for, named."""
        exps = self.experiences.get((own.episode, own.step), {})
        what = "an exp or a skip" if own.decides_late else "experience(s)"
        missing = [f"{agent_name(j)} {what}" for j, c in enumerate(self._announced(own, obs))
                   if c is None or len(exps.get(j, ())) < c]
        return ", ".join(missing) or "nothing"

    def advance(self) -> None:
        """Do every piece of work whose inputs are in."""
        while True:
            self.advisor.answer_ready()
            if self.asker.get is not None:
                if not self.asker.get.done:
                    return
                self._finish_decision(self.asker.answers())
                self.progress()
                continue
            if self.ending is not None:
                if not self._inputs_complete(*self.ending[:2]):
                    return
                self._end_step()
                continue
            if not self.observations:
                return
            self._on_observation(self.observations.popleft())

    def _on_observation(self, obs: m.Observation) -> None:
        own = self.own
        expected = (own.episode, own.step + 1) if own is not None else self.wire.cursor
        if (obs.episode, obs.step) != expected:
            self.wire.traffic.reject("obs", f"observation for episode {obs.episode} step {obs.step}, expected {expected}")
            return
        if not self.started:
            self.counters.cpu0 = cpu_s()
        self.started = True
        self.progress()
        if own is not None:
            from agent_node.replay import Transitions

            self.own = None
            mine = Transitions(own.obs, own.executed, np.array([obs.reward], dtype=np.float32), obs.obs[None],
                               obs.feasible[None], np.array([obs.outcome in self.terminal]))
            if own.decides_late:  # the rule decides now, with the transition complete; an acting agent says so
                own.shared = int(order.share(self.learner, own.phase, own.q_exec, own.active, own.episode, mine)[0])
                if own.active[0] and not own.shared:
                    self.wire.put(self.wire.skip_key, m.Skip(own.episode, own.step, self.i))
            if own.shared:
                exp = m.Experience(own.episode, own.step, self.i, own.obs[0], int(own.executed[0]), obs.reward,
                                   obs.obs, obs.feasible, obs.outcome in self.terminal, float(own.q_exec[0]))
                self.wire.put(self.wire.exp_key, exp)
                self.counters.sent[own.episode, KIND["experience"]] += 1
            self.ending = (own, obs, mine)
            return  # _advance ends the step once the experiences the observation announces are in
        self._begin_step(obs)

    def _inputs_complete(self, own: _Own, obs: m.Observation) -> bool:
        """Every experience of step t - 1 that the others announced has arrived (and every announcement)."""
        exps = self.experiences.get((own.episode, own.step), {})
        return all(c is not None and len(exps.get(j, ())) >= c for j, c in enumerate(self._announced(own, obs)))

    def _end_step(self) -> None:
        from agent_node.learner import Incoming
        from agent_node.replay import Transitions

        own, obs, mine = self.ending
        self.ending = None
        self.progress()
        counts = self._announced(own, obs)
        exps = self.experiences.pop((own.episode, own.step), {})
        self.skips.pop((own.episode, own.step), None)
        incoming = []
        for j in range(self.n):  # by sender id, as the engine
            got = exps.get(j, [])
            count = counts[j]
            if len(got) > count:
                self.wire.traffic.reject("exp", f"{len(got) - count} more experience(s) from agent_{j} than announced")
            for e in got[:count]:
                tr = Transitions(e.obs[None], np.array([e.action], dtype=np.int64), np.array([e.reward], np.float32),
                                 e.next_obs[None], e.next_mask[None], np.array([e.terminal]))
                incoming.append(Incoming(np.array([j], dtype=np.int64), np.array([True]), tr,
                                         np.array([e.q], dtype=np.float64)))
                self.counters.received[KIND["experience"]] += 1
        reached = own.active & (obs.outcome == int(Outcome.TARGET))
        order.learn(self.learner, own.phase, mine, own.active, incoming, reached, own.obs, own.episode, own.step)
        if obs.final:
            if self.method.auto:  # this agent's own switch, after the episode's last step (as the engine)
                switching.end_episode(self.method.rule, self.learner, own.episode)
            self.wire.cursor = (own.episode + 1, 0)
            self.on_episode_end(own.episode + 1)
        else:
            self.wire.cursor = (own.episode, own.step + 1)
            self._begin_step(obs)

    def _begin_step(self, obs: m.Observation) -> None:
        from agent_node.policy import epsilon

        e, t = obs.episode, obs.step
        if t == 0:
            self.learner.start_episode()
        phase = self.method.episode_phase(self.learner.rule_state, e)
        lc = self.learner_cfg
        eps = epsilon(e, self.episodes, lc.eps_start, lc.eps_end)
        own = _Own(e, t, phase, obs.obs[None], obs.mask[None], np.array([obs.active]))
        own.decision, asking = order.decide_and_ask(self.learner, phase, own.obs, own.mask, own.active, e, t, eps)
        self.counters.agent_steps += int(obs.active)
        self.own = own
        if asking is not None:
            if asking[0]:
                self.progress()
                self.asker.send(m.AdviceQuery(e, t, self.i, phase.advice, own.obs[0], own.mask[0],
                                              int(self.learner.successes[0]), float(own.decision.significance[0])))
                return  # _advance finishes the decision when the get is done
        self._finish_decision(None)

    def _finish_decision(self, answers) -> None:
        """Adopt advice (with the replies gathered; ``None``: no query, no answers), decide to share, and send the
        action."""
        from agent_node.decisions import Answers

        own = self.own
        phase = own.phase
        if phase.advice is not None and answers is None:
            answers = Answers.none(1, self.n)
        executed = order.adopt(self.learner, phase, own.decision, own.obs, own.mask, answers, own.episode, own.step)
        own.executed = executed
        own.q_exec = order.executed_q(phase, own.decision, executed)
        if own.q_exec is not None and not own.decides_late:  # a rule decided before the transition: its count
            # rides in the action
            own.shared = int(order.share(self.learner, phase, own.q_exec, own.active, own.episode, None)[0])
        if own.active[0]:  # the count rides in the action; the env server relays it to every agent
            self.wire.put(self.wire.act_key, m.Action(own.episode, own.step, self.i, int(executed[0]), own.shared))
