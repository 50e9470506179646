"""The agent node: one learner (a :class:`BatchedLearner` of one row) in its own process, over Zenoh.

It makes exactly the learner calls that :meth:`launch.sweep.engine.SweepEngine.run_episode` makes
for its row, in the same order and with one-row arrays, so that both runtimes give the same
episodes. Step t of episode e, for this agent i (docs/spec.md section 4):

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

import argparse
import os
import socket
import sys
import time
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent_node.methods import switch_episode_option
from env_server.mnt_core import scenario_config, scenario_option
from protocol import messages as m
from protocol.constants import (EXIT_CONFIG, EXIT_INTERRUPTED, EXIT_NODE_FAILED, EXIT_OK, EXIT_STOPPED,
                                TRANSFER_KINDS, Outcome)
from protocol.counters import Traffic, cpu_s, node_logger, peak_rss_kib
from protocol.keys import ENV_NODE, Keys, agent_name, parse_agent
from protocol.node_cli import (NodeOptions, node_parser, query_timeout_option, run_id_option, seed_option,
                               step_timeout_option, stop_on_sigterm)
from protocol.options import REQUIRED, check, given, option
from protocol.recording import LATE, OK, REJECTED, NullRecorder, field_of, open_recorder
from protocol.run_files import AGENT_EXT, checkpoint_due, node_file, prune, write_atomic, write_json
from protocol.session import CONGESTION, Inbox, Outlets, SessionError, callback, node_session

_KIND = {k: i for i, k in enumerate(TRANSFER_KINDS)}
_RECORDED_RX = frozenset({"obs", "exp", "stop", "query", "reply"})  # inbox tags that carry a message


class NodeFailure(RuntimeError):
    """The node cannot go on; the message says what it waited for."""


@dataclass(kw_only=True)
class AgentNodeConfig(NodeOptions):
    agent: int = option(REQUIRED, "agent id, 0-based", min=0)
    scenario: str = scenario_option()
    method: str = option(REQUIRED, "the transfer method")
    episodes: int = option(REQUIRED, "training episodes of the run", min=1)
    seed: int = seed_option()
    run_id: str = run_id_option()
    switch_episode: int | None = switch_episode_option()
    query_timeout: float = query_timeout_option()
    step_timeout: float = step_timeout_option()
    start_timeout: float = option(300.0, "seconds to wait for the env server to start the run", above=0)
    stop_timeout: float = option(60.0, "seconds to wait for the env server's stop after the final report", above=0)
    learner: dict = option(help="LearnerConfig fields (agent_node/config.py), e.g. '{\"lr\": 0.1}'", factory=dict)
    transfer: dict = option(help="TransferConfig fields (agent_node/config.py), e.g. '{\"etl_mutation\": 0.2}'",
                            factory=dict)

    def __post_init__(self) -> None:
        check(self)
        super().__post_init__()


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


@dataclass
class _Get:
    """An advice query in flight."""

    qid: int
    replies: dict[int, m.AdviceReply] = field(default_factory=dict)
    done: bool = False
    timed_out: bool = False
    sent_at: float = 0.0


class AgentNode:
    """One learner of a run."""

    def __init__(self, cfg: AgentNodeConfig) -> None:
        import torch

        torch.set_num_threads(1)
        from agent_node.learner import BatchedLearner, LearnerConfig
        from agent_node.methods import check_transfer_options, make_method
        from agent_node.transfer import TransferConfig

        self.cfg = cfg
        self.mnt = scenario_config(cfg.scenario, **cfg.env_overrides)
        self.n = self.mnt.n_agents
        if not 0 <= cfg.agent < self.n:
            raise ValueError(f"--agent {cfg.agent} is not an agent of {self.mnt.name} (0..{self.n - 1})")
        self.i = cfg.agent
        self.name = agent_name(cfg.agent)
        self.ctx = m.Context.of(self.mnt)
        self.keys = Keys(cfg.run_id)
        try:
            self.learner_cfg, transfer_cfg = LearnerConfig(**cfg.learner), TransferConfig(**cfg.transfer)
        except TypeError as exc:
            raise ValueError(f"--learner / --transfer: {exc}") from None
        self.method = make_method(cfg.method, cfg.episodes, cfg.switch_episode, transfer_cfg)
        check_transfer_options([cfg.method], cfg.transfer)
        self.learner = BatchedLearner(self.learner_cfg, transfer_cfg, self.mnt.obs_dim,
                                      np.array([cfg.seed], dtype=np.int64), np.array([cfg.agent], dtype=np.int64), self.n,
                                      self.mnt.max_steps)
        self.log = node_logger(self.name)
        self.traffic = Traffic(self.log)
        self.inbox = Inbox()
        self.sent = np.zeros((cfg.episodes, len(TRANSFER_KINDS)), dtype=np.int64)
        self.received = np.zeros(len(TRANSFER_KINDS), dtype=np.int64)
        self.advice_timeouts = 0
        self.late_replies = 0
        self.agent_steps = 0
        # --- protocol state
        self.cursor = (0, 0)  # the (episode, step) whose decisions and answers the learner state is ready for
        self.started = False
        self.finished = False  # final report sent
        self.stop: m.Stop | None = None
        self.observations: deque[m.Observation] = deque()
        self.own: _Own | None = None  # decided, waiting for the next observation
        self.ending: tuple[_Own, m.Observation] | None = None  # next observation in, waiting for experiences
        self.get: _Get | None = None
        self.queries: list[tuple[m.AdviceQuery, object]] = []  # deferred (message, zenoh query)
        self.experiences: dict[tuple[int, int], dict[int, list[m.Experience]]] = defaultdict(lambda: defaultdict(list))
        self._qid = 0
        self._env_gone_at: float | None = None
        self._cpu0 = 0.0
        self.get_rtt: list[float] = []  # advice get: sent -> every queryable done (s)
        self.answer_wait: list[float] = []  # a query's arrival -> its answer (s), deferral included
        self._waiting_since = time.monotonic()
        self.t_start = time.perf_counter()
        self._session = None
        self._advice_key = self.keys.advice(self.i)
        self.learner_s = 0.0  # CPU time of the main thread inside learner calls
        self.rec = NullRecorder()
        if cfg.resume_episode:
            self._load_checkpoint(cfg.resume_episode)

    def _call(self, method: str, *args):
        """``self.learner.<method>(*args)``, timed in CPU time (the learner's own compute, reported apart;
        not inflated when the process waits for a core)."""
        t = time.thread_time()
        out = getattr(self.learner, method)(*args)
        self.learner_s += time.thread_time() - t
        return out

    # ================================================================ wiring
    def _put(self, key, msg: m.Message) -> None:
        payload = m.encode(msg)
        self._outlets.put(key, payload)
        self.traffic.tx[msg.TYPE] += 1
        self.rec.tx(key, msg.TYPE, payload)

    def _decode(self, kind: type[m.Message], key: str, payload: bytes) -> m.Message | None:
        try:
            msg = m.decode(payload, self.ctx, kind)
        except m.MessageError as exc:
            self.traffic.reject(kind.TYPE, f"{exc} on {key}")
            return None
        self.traffic.rx[kind.TYPE] += 1
        return msg

    def _sender_ok(self, kind: str, key: str, who: int) -> bool:
        """The key's last chunk names ``who``, which is another agent."""
        named = parse_agent(self.keys.last_chunk(key))
        if named != who or who == self.i:
            self.traffic.reject(kind, f"key {key} does not name the sender agent_{who}, or names this agent")
            return False
        return True

    def run(self) -> int:
        cfg = self.cfg
        self.log.info("%s of run %s: %s, %s, %d episodes, seed %d", self.name, cfg.run_id, self.mnt.name,
                      self.method.name + (f" (switch at episode {self.method.switch_episode})"
                                          if self.method.switch_episode is not None else ""), cfg.episodes, cfg.seed)
        with node_session(cfg.listen, cfg.connect, cfg.mode, config_file=cfg.zenoh_config) as session:
            self._session = session
            self._act_key, self._exp_key = self.keys.act(self.i), self.keys.exp(self.i)
            self._outlets = Outlets(session, [self._act_key, self._exp_key])

            ib, keys = self.inbox, self.keys
            subs = [
                ib.subscribe(session, keys.obs(self.i), "obs"),
                ib.subscribe(session, keys.exp(), "exp", remote_only=True),
                ib.subscribe(session, keys.stop, "stop"),
                ib.liveliness(session, keys.alive(ENV_NODE), "alive"),
                ib.queryable(session, self._advice_key, "query"),
            ]
            token = session.liveliness().declare_token(keys.alive(self.name))
            try:
                self.rec = open_recorder(cfg.record, self.name, cfg.run_id, cfg.__dict__, field_of(self.mnt), self.log)
                code = self._loop()
            finally:
                for s in subs:
                    s.undeclare()
                token.undeclare()
                self.rec.close()
        return code

    # ============================================================= main loop
    def _loop(self) -> int:
        last_ready = 0.0
        while True:
            self._advance()
            if self.stop is not None and (self.finished or not self.stop.ok):
                if self.stop.ok:
                    self.log.info("run finished; %.1f s", time.perf_counter() - self.t_start)
                    return EXIT_OK
                self.log.error("the env server stopped the run: %s", self.stop.reason)
                return EXIT_STOPPED
            now = time.monotonic()
            if not self.started and now - last_ready >= 0.5:
                self._put(self.keys.ready(self.i), m.Ready(
                    agent=self.i, scenario=self.mnt.name, method=self.method.name,
                    switch_episode=self.method.switch_episode, episodes=self.cfg.episodes, seed=self.cfg.seed,
                    pid=os.getpid(), host=socket.gethostname(), start_episode=self.cfg.resume_episode))
                last_ready = now
            self._check_timeout(now)
            item = self.inbox.get(0.25 if not self.started else 0.5)
            if item is not None:
                self._receive(item)

    def _check_timeout(self, now: float) -> None:
        waited = now - self._waiting_since
        cfg = self.cfg
        if self.get is not None:
            if waited > cfg.query_timeout + 10.0:
                raise NodeFailure(f"the advice query of episode {self.own.episode} step {self.own.step} never "
                                  f"finished ({waited:.0f} s)")
        elif self.ending is not None:
            if waited > cfg.step_timeout:
                own, obs = self.ending
                raise NodeFailure(f"waited {waited:.0f} s for {self._missing(own.episode, own.step, obs.shared)} of episode "
                                  f"{own.episode} step {own.step}")
        elif not self.started:
            if waited > cfg.start_timeout:
                raise NodeFailure(f"the env server did not start the run within {cfg.start_timeout:g} s")
        elif self.finished:
            if self._env_gone_at is not None and now - self._env_gone_at > 2.0:
                raise NodeFailure("the env server left the run without a stop message")
            if waited > cfg.stop_timeout:
                raise NodeFailure(f"no stop from the env server within {cfg.stop_timeout:g} s of the final report")
        elif waited > cfg.step_timeout:
            raise NodeFailure(f"no observation for episode {self.cursor[0]} step {self.cursor[1]} within "
                              f"{cfg.step_timeout:g} s")

    def _missing(self, episode: int, step: int, shared: np.ndarray) -> str:
        exps = self.experiences.get((episode, step), {})
        missing = [f"{agent_name(j)} experience(s)" for j in range(self.n)
                   if j != self.i and len(exps.get(j, ())) < shared[j]]
        return ", ".join(missing) or "nothing"

    def _out_of_reach(self, kind: str, who: int, k: tuple[int, int]) -> bool:
        """Reject (count) a message for a step past the run's end or past the next episode: no agent is ever more
        than one episode ahead of another (every agent acts at step 0), and nothing is kept that never comes."""
        if k[0] < self.cfg.episodes and k[0] <= self.cursor[0] + 1:
            return False
        self.traffic.reject(kind, f"{kind} of agent_{who} for {k}, out of reach from {self.cursor}")
        return True

    def _progress(self) -> None:
        self._waiting_since = time.monotonic()

    def _receive(self, item) -> None:
        """Dispatch an inbox item and record it (rx) if it carries a message, marked as dropped or not."""
        if item[0] not in _RECORDED_RX:
            self._dispatch(item)
            return
        rejected, late = self.traffic.rejected.total(), self.late_replies
        try:
            self._dispatch(item)
        finally:
            status = REJECTED if self.traffic.rejected.total() > rejected else LATE if self.late_replies > late else OK
            self.rec.rx(item[1], item[0], item[2], status)

    def _dispatch(self, item) -> None:
        tag, key, payload, extra = item
        if tag == "query":
            self._on_query(key, payload, extra)
        elif tag == "reply":
            self._on_reply(key, payload, extra)
        elif tag == "reply_err":
            text = payload.decode(errors="replace")
            if self.get is None or self.get.qid != extra:
                self.late_replies += 1
            elif "timeout" not in text.lower():
                self.traffic.reject("reply", f"error reply {text[:80]!r}")
            elif not self.get.timed_out:  # Zenoh reports the timeout as an error reply
                self.get.timed_out = True
                self.advice_timeouts += 1
                self.log.warning("advice query of episode %d step %d timed out after %g s; the advisors that did not "
                                 "answer are skipped for this step", self.own.episode, self.own.step,
                                 self.cfg.query_timeout)
        elif tag == "get_done":
            if self.get is not None and self.get.qid == extra:
                self.get.done = True
                self.get_rtt.append(time.perf_counter() - self.get.sent_at)
        elif tag == "obs":
            msg = self._decode(m.Observation, key, payload)
            if msg is not None:
                if msg.agent != self.i:
                    self.traffic.reject("obs", f"observation of agent_{msg.agent} on {key}")
                else:
                    self.observations.append(msg)
        elif tag == "exp":
            msg = self._decode(m.Experience, key, payload)
            if msg is not None and self._sender_ok("exp", key, msg.sender):
                k = (msg.episode, msg.step)
                if self._out_of_reach("exp", msg.sender, k):
                    pass
                elif k < self.cursor:
                    self.traffic.reject("exp", f"experience of agent_{msg.sender} for a step already ended {k}")
                else:
                    self.experiences[k][msg.sender].append(msg)
        elif tag == "stop":
            msg = self._decode(m.Stop, key, payload)
            if msg is not None:
                self.stop = msg
        elif tag == "alive":
            if payload == b"-" and self.stop is None:
                if not self.finished:
                    raise NodeFailure("the env server left the run (its session closed or its process died)")
                self._env_gone_at = time.monotonic()  # the stop may still be on its way

    # ============================================================== stepping
    def _advance(self) -> None:
        """Do every piece of work whose inputs are in."""
        while True:
            self._answer_queries()
            if self.get is not None:
                if not self.get.done:
                    return
                self._finish_decision()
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
        expected = (own.episode, own.step + 1) if own is not None else self.cursor
        if (obs.episode, obs.step) != expected:
            self.traffic.reject("obs", f"observation for episode {obs.episode} step {obs.step}, expected {expected}")
            return
        if not self.started:
            self._cpu0 = cpu_s()
        self.started = True
        self._progress()
        if own is not None:
            self.own = None
            if own.shared:
                exp = m.Experience(own.episode, own.step, self.i, own.obs[0], int(own.executed[0]), obs.reward,
                                   obs.obs, obs.feasible, obs.outcome in self.mnt.terminal_outcomes,
                                   float(own.q_exec[0]))
                self._put(self._exp_key, exp)
                self.sent[own.episode, _KIND["experience"]] += 1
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
        self._progress()
        k = (own.episode, own.step)
        exps = self.experiences.pop(k, {})
        reward = np.array([obs.reward], dtype=np.float32)
        mine = Transitions(own.obs, own.executed, reward, obs.obs[None], obs.feasible[None],
                           np.array([obs.outcome in self.mnt.terminal_outcomes]))
        incoming = []
        for j in range(self.n):  # by sender id, as the engine
            got = exps.get(j, [])
            count = 0 if j == self.i else int(obs.shared[j])
            if len(got) > count:
                self.traffic.reject("exp", f"{len(got) - count} more experience(s) from agent_{j} than announced")
            for e in got[:count]:
                tr = Transitions(e.obs[None], np.array([e.action], dtype=np.int64), np.array([e.reward], np.float32),
                                 e.next_obs[None], e.next_mask[None], np.array([e.terminal]))
                incoming.append(Incoming(np.array([j], dtype=np.int64), np.array([True]), tr,
                                         np.array([e.q], dtype=np.float64)))
                self.received[_KIND["experience"]] += 1
        reached = own.active & (obs.outcome == int(Outcome.TARGET))
        self._call("end_step", own.phase, mine, own.active, incoming, reached, own.obs, own.episode, own.step)
        if obs.final:
            self.cursor = (own.episode + 1, 0)
            if own.episode + 1 == self.cfg.episodes:
                self._finish()
            elif checkpoint_due(self.cfg.checkpoint_every, own.episode + 1, self.cfg.episodes):
                self._save_checkpoint(own.episode + 1)
        else:
            self.cursor = (own.episode, own.step + 1)
            self._begin_step(obs)

    def _begin_step(self, obs: m.Observation) -> None:
        from agent_node.learner import Answers
        from agent_node.policy import epsilon

        e, t = obs.episode, obs.step
        if t == 0:
            self._call("start_episode")
        phase = self.method.phase(e)
        lc = self.learner_cfg
        eps = epsilon(e, self.cfg.episodes, lc.eps_start, lc.eps_end)
        own = _Own(e, t, phase, obs.obs[None], obs.mask[None], np.array([obs.active]))
        own.decision = self._call("decide", own.obs, own.mask, own.active, e, t, eps)
        self.agent_steps += int(obs.active)
        self.own = own
        if phase.advice is not None:
            asking = self._call("ask", phase.advice, own.obs, own.active, e, t)
            if asking[0]:
                self._send_query(own, phase.advice)
                return  # _advance finishes the decision when the get is done
        self._finish_decision(empty=Answers(*(np.zeros((1, self.n), dt) for dt in (bool, np.int64, np.int64, np.float64))))

    def _send_query(self, own: _Own, kind: str) -> None:
        import zenoh

        self._qid += 1
        qid = self._qid
        put = self.inbox.put

        def on_reply(reply) -> None:
            ok = reply.ok
            if ok is not None:
                put(("reply", str(ok.key_expr), ok.payload.to_bytes(), qid))
            else:
                put(("reply_err", "", reply.err.payload.to_bytes(), qid))

        def on_done() -> None:
            put(("get_done", "", b"", qid))

        d = own.decision
        query = m.AdviceQuery(own.episode, own.step, self.i, kind, own.obs[0], own.mask[0],
                              int(self.learner.successes[0]), float(d.significance[0]))
        self.get = _Get(qid, sent_at=time.perf_counter())
        self._progress()
        payload = m.encode(query)
        self._session.get(self.keys.advice(), callback(on_reply, on_done), payload=payload,
                          target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=self.cfg.query_timeout, congestion_control=CONGESTION,
                          allowed_destination=zenoh.Locality.REMOTE)
        self.traffic.tx["query"] += 1
        self.sent[own.episode, _KIND["advice_query"]] += 1
        self.rec.tx(self.keys.advice(), "query", payload)

    def _on_reply(self, key: str, payload: bytes, qid: int) -> None:
        g = self.get
        if g is None or g.qid != qid or g.done:
            self.late_replies += 1
            return
        msg = self._decode(m.AdviceReply, key, payload)
        if msg is None or not self._sender_ok("reply", key, msg.advisor):
            return
        own = self.own
        if (msg.episode, msg.step, msg.advisee) != (own.episode, own.step, self.i):
            self.traffic.reject("reply", f"reply for agent_{msg.advisee} episode {msg.episode} step {msg.step}")
        elif msg.advisor in g.replies:
            self.traffic.reject("reply", f"second reply from agent_{msg.advisor}")
        else:
            g.replies[msg.advisor] = msg
            self.received[_KIND["advice_reply"]] += 1

    def _finish_decision(self, empty=None) -> None:
        from agent_node.learner import Answers

        own = self.own
        phase = own.phase
        executed = own.decision.action
        if phase.advice is not None:
            answers = empty
            if answers is None:  # gather the replies into (1, n), column = advisor id, as the engine
                answers = Answers(np.zeros((1, self.n), bool), np.zeros((1, self.n), np.int64),
                                  np.zeros((1, self.n), np.int64), np.zeros((1, self.n), np.float64))
                for j, r in self.get.replies.items():
                    answers.gives[0, j] = True
                    answers.action[0, j] = r.action
                    answers.successes[0, j] = r.successes
                    answers.significance[0, j] = r.significance
                self.get = None
                self._progress()
            executed = self._call("adopt", phase.advice, own.decision, own.obs, own.mask, answers, phase.mutate,
                                          own.episode, own.step)
        own.executed = executed
        if phase.share:
            own.q_exec = own.decision.q[np.arange(1), executed].astype(np.float64)
            own.shared = int(self._call("share", own.q_exec, own.active, own.episode)[0])
        if own.active[0]:  # the count rides in the action; the env server relays it to every agent
            self._put(self._act_key, m.Action(own.episode, own.step, self.i, int(executed[0]), own.shared))

    # =============================================================== advice
    def _on_query(self, key: str, payload: bytes, extra) -> None:
        query, arrived = extra
        try:
            msg = m.decode(payload, self.ctx, m.AdviceQuery)
        except m.MessageError as exc:
            self.traffic.reject("query", str(exc))
            query.drop()
            return
        if msg.advisee == self.i or self._out_of_reach("query", msg.advisee, (msg.episode, msg.step)):
            if msg.advisee == self.i:  # never our own get: it targets remote queryables only
                self.traffic.reject("query", "a query in this agent's name")
            query.drop()
            return
        self.traffic.rx["query"] += 1
        self.received[_KIND["advice_query"]] += 1
        self.queries.append((msg, query, arrived))

    def _answer_queries(self) -> None:
        """Answer every deferred query of the step the learner is ready for (in one learner call); drop stale ones."""
        if not self.queries:
            return
        keep, ready = [], []
        for item in self.queries:
            msg, query, arrived = item
            k = (msg.episode, msg.step)
            if k > self.cursor:
                keep.append(item)
            elif k < self.cursor:
                self.traffic.reject("query", f"query of agent_{msg.advisee} for {k}, a step this node has ended")
                query.drop()
            elif msg.kind != self.method.phase(msg.episode).advice:
                self.traffic.reject("query", f"advice kind {msg.kind!r}; this node's rule in episode {msg.episode} "
                                             f"is {self.method.phase(msg.episode).advice!r}")
                query.drop()
            else:
                ready.append(item)
        self.queries = keep
        if ready:
            self._answer(ready)

    def _answer(self, items: list) -> None:
        """Answer queries of one step: one ``answer`` call, one query observation per network slice (as the
        engine, which answers every (advisee, advisor) pair of a step in one call)."""
        qs = [q for q, _, _ in items]
        e, t, kind = qs[0].episode, qs[0].step, qs[0].kind
        k = len(qs)
        ans = self._call("answer", kind, np.stack([q.obs for q in qs]), np.stack([q.mask for q in qs]),
                         np.array([q.successes for q in qs], dtype=np.int64),
                         np.array([q.significance for q in qs], dtype=np.float64),
                         np.array([q.advisee for q in qs], dtype=np.int64), np.ones(k, dtype=bool), e, t,
                         np.zeros(k, dtype=np.int64))
        now = time.perf_counter()
        for j, (q, query, arrived) in enumerate(items):
            if ans.gives[j]:
                reply = m.AdviceReply(e, t, self.i, q.advisee, int(ans.action[j]), int(ans.successes[j]),
                                      float(ans.significance[j]))
                payload = m.encode(reply)
                query.reply(self._advice_key, payload)
                self.traffic.tx["reply"] += 1
                self.sent[e, _KIND["advice_reply"]] += 1
                self.rec.tx(self._advice_key, "reply", payload)
            query.drop()
            self.answer_wait.append(now - arrived)

    # =========================================================== checkpoints
    _COUNTERS = ("advice_timeouts", "late_replies", "agent_steps")

    def _save_checkpoint(self, episodes_done: int) -> None:
        """The learner (networks, replay buffer, transfer state) and this node's counters, tensors and plain
        values only. Plain SGD keeps no optimizer state, and every random draw is keyed by (seed, agent,
        episode, step), so the episode count is the whole random state."""
        import torch

        state = {
            "episodes_done": episodes_done, "agent": self.i, "method": self.method.name, "seed": self.cfg.seed,
            "learner": self.learner.state_dict(), "sent": torch.from_numpy(self.sent[:episodes_done].copy()),
            "received": torch.from_numpy(self.received.copy()),
            "traffic": self.traffic.state(),
        } | {name: getattr(self, name) for name in self._COUNTERS}
        path = node_file(self.cfg.checkpoint_dir, episodes_done, self.name, AGENT_EXT)
        write_atomic(path, lambda tmp: torch.save(state, tmp))
        prune(self.cfg.checkpoint_dir, self.name, AGENT_EXT)
        self.log.info("checkpoint after episode %d: %s", episodes_done - 1, path)

    def _load_checkpoint(self, episodes_done: int) -> None:
        import torch

        path = node_file(self.cfg.checkpoint_dir, episodes_done, self.name, AGENT_EXT)
        try:
            state = torch.load(path, weights_only=True)
            mine = (state["episodes_done"], state["agent"], state["method"], state["seed"])
            if mine != (episodes_done, self.i, self.method.name, self.cfg.seed):
                raise ValueError(f"it holds episodes {mine[0]}, agent {mine[1]}, method {mine[2]}, seed {mine[3]}")
            self.learner.load_state_dict(state["learner"])
        except (OSError, KeyError, ValueError, RuntimeError) as exc:
            raise ValueError(f"cannot resume from {path}: {exc}") from None
        self.sent[:episodes_done] = state["sent"].numpy()
        self.received[:] = state["received"].numpy()
        self.traffic.restore(state["traffic"])
        for name in self._COUNTERS:
            setattr(self, name, state[name])
        self.cursor = (episodes_done, 0)
        self.log.info("resuming at episode %d from %s", episodes_done, path)

    # ================================================================= end
    def report(self) -> m.Report:
        return m.Report(agent=self.i, episodes=self.cfg.episodes, sent=self.sent.sum(0), sent_per_episode=self.sent,
                        received=self.received, rejected=dict(self.traffic.rejected),
                        advice_timeouts=self.advice_timeouts, late_replies=self.late_replies,
                        env_messages=self.traffic.counts(), peak_rss_kib=peak_rss_kib(),
                        wall_s=time.perf_counter() - self.t_start, agent_steps=self.agent_steps,
                        learner_s=self.learner_s, cpu_s=cpu_s() - self._cpu0, timings=self._timings())

    def _timings(self) -> dict[str, float]:
        out = {}
        for name, values in (("get_rtt_ms", self.get_rtt), ("answer_ms", self.answer_wait)):
            if values:
                v = np.asarray(values) * 1000.0
                out |= {f"{name}_p50": float(np.percentile(v, 50)), f"{name}_p90": float(np.percentile(v, 90)),
                        f"{name}_max": float(v.max())}
        return out

    def _finish(self) -> None:
        self.finished = True
        self._progress()
        rep = self.report()
        self._put(self.keys.report(self.i), rep)
        if self.cfg.out is not None:
            from env_server.node import report_dict

            out = Path(self.cfg.out)
            out.mkdir(parents=True, exist_ok=True)
            write_json(out / f"{self.name}.json", report_dict(rep) | {"agent": self.name, "pid": os.getpid()})


def build_parser() -> argparse.ArgumentParser:
    """``python -m agent_node``, generated from :class:`AgentNodeConfig`."""
    return node_parser(AgentNodeConfig, "python -m agent_node", "One learner node of a kth run; --out gets "
                       "agent_<i>.json (this node's report).")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = node_logger(f"agent_{args.agent}")
    stop_on_sigterm()
    try:
        node = AgentNode(AgentNodeConfig(**given(args, AgentNodeConfig)))
    except ValueError as exc:
        log.error("configuration error: %s", exc)
        return EXIT_CONFIG
    try:
        return node.run()
    except SessionError as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    except NodeFailure as exc:
        log.error("%s", exc)
        return EXIT_NODE_FAILED
    except KeyboardInterrupt:
        log.error("interrupted")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
