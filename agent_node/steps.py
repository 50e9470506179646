"""The step order of one agent node (docs/spec.md section 4): observations in, learner calls, experiences and actions out.

It makes exactly the learner calls that :meth:`launch.sweep.engine.SweepEngine.run_episode` makes
for its row, through the same functions of :mod:`agent_node.step_order` and with one-row arrays, so
that both runtimes give the same episodes. Step t of episode e, for this agent i (docs/spec.md section 4):

1. ``Observation(e, t)`` arrives. If t > 0 it ends step t - 1 first: it builds its own
   transition from the observation (reward, outcome, next observation and mask), publishes its
   experience if it decided to share it, waits until the experiences of step t - 1 that the
   observation's ``shared`` counts announce (each agent's count, relayed by the env server from its
   action) are in, then calls ``end_step`` with its own transition and the received ones by sender
   id. Only then may it answer queries for step t.
2. If the observation is final the episode is over. Otherwise it calls ``decide``; with an
   advice rule ``ask``, and when asking one Zenoh ``get`` on ``advice/*`` whose replies
   (one per qualifying advisor, on the advisor's own key) come back through a callback; the
   main thread keeps answering other agents' queries while it waits. Then ``adopt``, ``share``
   (the broadcast count of step t is known now: it depends only on the end-of-(t-1) state), and
   the action with that count to the env server (active agents only; a done agent shares nothing).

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
        self.ending: tuple[_Own, m.Observation] | None = None  # next observation in, waiting for experiences
        self.experiences: dict[tuple[int, int], dict[int, list[m.Experience]]] = defaultdict(lambda: defaultdict(list))

    def progress(self) -> None:
        """Something the node waited for came: its wait timers start again."""
        self.waiting_since = time.monotonic()

    def on_experience(self, item: Sample) -> None:
        wire = self.wire
        msg = wire.decode(m.Experience, item.key, item.payload)
        if msg is None or not wire.sender_ok("exp", item.key, msg.sender):
            return
        k = (msg.episode, msg.step)
        if wire.out_of_reach("exp", msg.sender, k):
            return
        if k < wire.cursor:
            wire.traffic.reject("exp", f"experience of agent_{msg.sender} for a step already ended {k}")
        else:
            self.experiences[k][msg.sender].append(msg)

    def missing(self, episode: int, step: int, shared: np.ndarray) -> str:
        exps = self.experiences.get((episode, step), {})
        missing = [f"{agent_name(j)} experience(s)" for j in range(self.n)
                   if j != self.i and len(exps.get(j, ())) < shared[j]]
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
                if not self._inputs_complete(*self.ending):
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
            self.own = None
            if own.shared:
                exp = m.Experience(own.episode, own.step, self.i, own.obs[0], int(own.executed[0]), obs.reward,
                                   obs.obs, obs.feasible, obs.outcome in self.terminal, float(own.q_exec[0]))
                self.wire.put(self.wire.exp_key, exp)
                self.counters.sent[own.episode, KIND["experience"]] += 1
            self.ending = (own, obs)
            return  # _advance ends the step once the experiences the observation announces are in
        self._begin_step(obs)

    def _inputs_complete(self, own: _Own, obs: m.Observation) -> bool:
        """Every experience of step t - 1 that ``obs.shared`` announces has arrived."""
        exps = self.experiences.get((own.episode, own.step), {})
        return all(len(exps.get(j, ())) >= c for j, c in enumerate(obs.shared.tolist()) if j != self.i)

    def _end_step(self) -> None:
        from agent_node.learner import Incoming
        from agent_node.replay import Transitions

        own, obs = self.ending
        self.ending = None
        self.progress()
        exps = self.experiences.pop((own.episode, own.step), {})
        reward = np.array([obs.reward], dtype=np.float32)
        mine = Transitions(own.obs, own.executed, reward, obs.obs[None], obs.feasible[None],
                           np.array([obs.outcome in self.terminal]))
        incoming = []
        for j in range(self.n):  # by sender id, as the engine
            got = exps.get(j, [])
            count = 0 if j == self.i else int(obs.shared[j])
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
        phase = self.method.phase(e)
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
        if own.q_exec is not None:  # a rule decided before the transition: its count rides in the action
            own.shared = int(order.share(self.learner, phase, own.q_exec, own.active, own.episode, None)[0])
        if own.active[0]:  # the count rides in the action; the env server relays it to every agent
            self.wire.put(self.wire.act_key, m.Action(own.episode, own.step, self.i, int(executed[0]), own.shared))
