"""Advice over Zenoh, both sides: the agent's own get to the others (:class:`Asker`) and its answers (:class:`Advisor`).

A get on ``advice/*`` collects at most one reply per advisor through a callback; the callbacks only enqueue
:class:`Reply`, :class:`ReplyError` and :class:`GetDone` items, which the main thread hands back here. Queries for
a step the node has not reached yet are kept and answered once it has (every answer of step t uses the learner
state at the end of step t - 1), all of one step in one learner call, as the engine answers them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import zenoh

from agent_node.counters import KIND, Counters
from agent_node.wiring import Wiring
from protocol import messages as m
from protocol.session import CONGESTION, QueryItem, callback


class Reply(NamedTuple):
    """An advisor's reply to this node's get ``qid``."""

    key: str
    payload: bytes
    qid: int


class ReplyError(NamedTuple):
    """An error reply to get ``qid`` (Zenoh ends a get at its timeout with one)."""

    text: str
    qid: int


class GetDone(NamedTuple):
    """Every queryable has dropped get ``qid``, or it timed out: no reply comes after this."""

    qid: int


@dataclass
class _Get:
    """An advice query in flight."""

    qid: int
    episode: int
    step: int
    replies: dict[int, m.AdviceReply] = field(default_factory=dict)
    done: bool = False
    timed_out: bool = False
    sent_at: float = 0.0


class Asker:
    """This node's advice gets: one at a time, its replies gathered by advisor id."""

    def __init__(self, wire: Wiring, counters: Counters, n: int, query_timeout: float) -> None:
        self.wire, self.counters, self.n, self.query_timeout = wire, counters, n, query_timeout
        self.get: _Get | None = None
        self._qid = 0

    def send(self, query: m.AdviceQuery) -> None:
        """One get on ``advice/*`` (remote queryables only) carrying ``query``."""
        self._qid += 1
        qid, put = self._qid, self.wire.inbox.put

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                put(Reply(str(ok.key_expr), ok.payload.to_bytes(), qid))
            else:
                put(ReplyError(reply.err.payload.to_bytes().decode(errors="replace"), qid))

        self.get = _Get(qid, query.episode, query.step, sent_at=time.perf_counter())
        payload = m.encode(query)
        selector = self.wire.keys.advice()
        self.wire.session.get(selector, callback(on_reply, lambda: put(GetDone(qid))), payload=payload,
                              target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                              timeout=self.query_timeout, congestion_control=CONGESTION,
                              allowed_destination=zenoh.Locality.REMOTE)
        self.wire.sent(selector, "query", payload)
        self.counters.sent[query.episode, KIND["advice_query"]] += 1

    def _current(self, qid: int) -> _Get | None:
        g = self.get
        return g if g is not None and g.qid == qid else None

    def on_reply(self, item: Reply) -> None:
        g = self._current(item.qid)
        if g is None or g.done:
            self.counters.late_replies += 1
            return
        wire = self.wire
        msg = wire.decode(m.AdviceReply, item.key, item.payload)
        if msg is None or not wire.sender_ok("reply", item.key, msg.advisor):
            return
        if (msg.episode, msg.step, msg.advisee) != (g.episode, g.step, wire.i):
            wire.traffic.reject("reply", f"reply for agent_{msg.advisee} episode {msg.episode} step {msg.step}")
        elif msg.advisor in g.replies:
            wire.traffic.reject("reply", f"second reply from agent_{msg.advisor}")
        else:
            g.replies[msg.advisor] = msg
            self.counters.received[KIND["advice_reply"]] += 1

    def on_error(self, item: ReplyError) -> None:
        g = self._current(item.qid)
        if g is None:
            self.counters.late_replies += 1
        elif "timeout" not in item.text.lower():
            self.wire.traffic.reject("reply", f"error reply {item.text[:80]!r}")
        elif not g.timed_out:  # Zenoh reports the timeout as an error reply
            g.timed_out = True
            self.counters.advice_timeouts += 1
            self.wire.log.warning("advice query of episode %d step %d timed out after %g s; the advisors that did not "
                                  "answer are skipped for this step", g.episode, g.step, self.query_timeout)

    def on_done(self, item: GetDone) -> None:
        g = self._current(item.qid)
        if g is not None:
            g.done = True
            self.counters.get_rtt.append(time.perf_counter() - g.sent_at)

    def answers(self) -> Any:
        """The finished get's replies as (1, n) :class:`~agent_node.learner.Answers`, column = advisor id (as the
        engine gathers them); the get is over."""
        from agent_node.decisions import Answers

        out = Answers.none(1, self.n)
        for j, r in self.get.replies.items():
            out.gives[0, j] = True
            out.action[0, j] = r.action
            out.successes[0, j] = r.successes
            out.significance[0, j] = r.significance
        self.get = None
        return out


class Advisor:
    """Answers the other agents' queries on this node's queryable ``advice/agent_<i>``."""

    def __init__(self, wire: Wiring, counters: Counters, learner: Any, method: Any) -> None:
        self.wire, self.counters, self.learner, self.method = wire, counters, learner, method
        self.queries: list[tuple[m.AdviceQuery, QueryItem]] = []  # kept until the node reaches their step

    def on_query(self, item: QueryItem) -> None:
        wire, query = self.wire, item.query
        try:
            msg = m.decode(item.payload, wire.ctx, m.AdviceQuery)
        except m.MessageError as exc:
            wire.traffic.reject("query", str(exc))
            query.drop()
            return
        if msg.advisee == wire.i or wire.out_of_reach("query", msg.advisee, (msg.episode, msg.step)):
            if msg.advisee == wire.i:  # never our own get: it targets remote queryables only
                wire.traffic.reject("query", "a query in this agent's name")
            query.drop()
            return
        wire.traffic.rx["query"] += 1
        self.counters.received[KIND["advice_query"]] += 1
        self.queries.append((msg, item))

    def answer_ready(self) -> None:
        """Answer every kept query of the step the learner is ready for (in one learner call); drop stale ones."""
        if not self.queries:
            return
        cursor, keep, ready = self.wire.cursor, [], []
        for msg, item in self.queries:
            k = (msg.episode, msg.step)
            rule = self.method.advice_kind(msg.episode)
            if k > cursor:
                keep.append((msg, item))
            elif k < cursor:
                self.wire.traffic.reject("query", f"query of agent_{msg.advisee} for {k}, a step this node has ended")
                item.query.drop()
            elif msg.kind != rule:
                self.wire.traffic.reject("query", f"advice kind {msg.kind!r}; this node's rule in episode "
                                                  f"{msg.episode} is {rule!r}")
                item.query.drop()
            else:
                ready.append((msg, item))
        self.queries = keep
        if ready:
            self._answer(ready)

    def _answer(self, ready: list[tuple[m.AdviceQuery, QueryItem]]) -> None:
        """Answer queries of one step: one ``answer`` call, one query observation per network slice (as the
        engine, which answers every (advisee, advisor) pair of a step in one call)."""
        qs = [q for q, _ in ready]
        e, t, kind, k = qs[0].episode, qs[0].step, qs[0].kind, len(qs)
        ans = self.learner.answer(kind=kind, obs=np.stack([q.obs for q in qs]), mask=np.stack([q.mask for q in qs]),
                                  successes=np.array([q.successes for q in qs], dtype=np.int64),
                                  significance=np.array([q.significance for q in qs], dtype=np.float64),
                                  advisee=np.array([q.advisee for q in qs], dtype=np.int64),
                                  valid=np.ones(k, dtype=bool), episode=e, step=t, rows=np.zeros(k, dtype=np.int64))
        now, wire = time.perf_counter(), self.wire
        for j, (q, item) in enumerate(ready):
            if ans.gives[j]:
                reply = m.AdviceReply(e, t, wire.i, q.advisee, int(ans.action[j]), int(ans.successes[j]),
                                      float(ans.significance[j]))
                payload = m.encode(reply)
                item.query.reply(wire.advice_key, payload)
                wire.sent(wire.advice_key, "reply", payload)
                self.counters.sent[e, KIND["advice_reply"]] += 1
            item.query.drop()
            self.counters.answer_wait.append(now - item.arrived)
