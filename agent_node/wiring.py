"""An agent node's Zenoh side: what it declares, how it sends, and the checks of everything it receives.

Every message it sends goes through :meth:`Wiring.put` (counted by type, recorded); every message it
receives is decoded by :meth:`Wiring.decode` (counted, or rejected with the reason). The main thread
drains :attr:`Wiring.inbox`; the callbacks only enqueue (``protocol.session.Inbox``).
"""

from __future__ import annotations

import logging
from typing import Any

import zenoh

from protocol import messages as m
from protocol.counters import Traffic
from protocol.keys import ENV_NODE, Keys, agent_name, parse_agent
from protocol.recording import NullRecorder, open_recorder
from protocol.session import Inbox, Outlets


class Wiring:
    """Agent ``agent``'s publishers, subscriptions, queryable and liveliness token, its traffic counters and record.

    ``cursor``: the (episode, step) whose decisions and answers the learner state is ready for; messages are
    judged in place or not against it (:meth:`out_of_reach`).
    """

    def __init__(self, agent: int, keys: Keys, ctx: m.Context, episodes: int, log: logging.Logger) -> None:
        self.i, self.keys, self.ctx, self.episodes, self.log = agent, keys, ctx, episodes, log
        self.name = agent_name(agent)
        self.traffic = Traffic(log)
        self.inbox = Inbox()
        self.rec = NullRecorder()
        self.session: zenoh.Session | None = None
        self.cursor = (0, 0)
        self.act_key, self.exp_key, self.advice_key = keys.act(agent), keys.exp(agent), keys.advice(agent)
        self.skip_key = keys.skip(agent)
        self.eval_act_key = keys.eval_act(agent)
        self._outlets: Outlets | None = None
        self._declared: list = []

    def open(self, session: zenoh.Session, record, run_id: str, config: dict[str, Any], field: dict[str, int]) -> None:
        """Declare publishers, then subscriptions, the queryable and the token (all before the first ``ready``)."""
        self.session = session
        self._outlets = Outlets(session, [self.act_key, self.exp_key, self.skip_key, self.eval_act_key])
        ib, keys = self.inbox, self.keys
        self._declared = [
            ib.subscribe(session, keys.obs(self.i), "obs"),
            ib.subscribe(session, keys.eval_obs(self.i), "eval_obs"),
            ib.subscribe(session, keys.exp(), "exp", remote_only=True),
            ib.subscribe(session, keys.skip(), "skip", remote_only=True),
            ib.subscribe(session, keys.stop, "stop"),
            ib.subscribe(session, keys.error(self.i), "error"),
            ib.liveliness(session, keys.alive(ENV_NODE), "alive"),
            ib.queryable(session, self.advice_key, "query"),
            session.liveliness().declare_token(keys.alive(self.name)),
        ]
        self.rec = open_recorder(record, self.name, run_id, config, field, self.log)

    def close(self) -> None:
        """Undeclare everything; close the record."""
        for d in self._declared:
            d.undeclare()
        self._declared = []
        self.rec.close()

    def put(self, key, msg: m.Message) -> None:
        """Send ``msg`` on ``key``; count and record it."""
        payload = m.encode(msg)
        self._outlets.put(key, payload)
        self.sent(key, msg.TYPE, payload)

    def sent(self, key, msg_type: str, payload: bytes) -> None:
        """Count and record a message sent otherwise (a get's query, a query's reply)."""
        self.traffic.tx[msg_type] += 1
        self.rec.tx(key, msg_type, payload)

    def decode(self, kind: type[m.Message], key: str, payload: bytes) -> m.Message | None:
        """The message, counted as received; None (rejected, counted) if it does not decode as ``kind``."""
        msg = self.traffic.parse(kind, payload, self.ctx, key)
        if msg is None:
            return None
        self.traffic.rx[kind.TYPE] += 1
        return msg

    def sender_ok(self, kind: str, key: str, who: int) -> bool:
        """The key's last chunk names ``who``, which is another agent (else rejected)."""
        named = parse_agent(self.keys.last_chunk(key))
        if named != who or who == self.i:
            self.traffic.reject(kind, f"key {key} does not name the sender agent_{who}, or names this agent")
            return False
        return True

    def out_of_reach(self, kind: str, who: int, k: tuple[int, int]) -> bool:
        """Reject (count) a message for a step past the run's end or past the next episode: no agent is ever more
        than one episode ahead of another (every agent acts at step 0), and nothing is kept that never comes."""
        if k[0] < self.episodes and k[0] <= self.cursor[0] + 1:
            return False
        self.traffic.reject(kind, f"{kind} of agent_{who} for {k}, out of reach from {self.cursor}")
        return True
