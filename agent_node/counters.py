"""What an agent node counts for its report (protocol/README.md, the ``report`` fields), and its checkpoint state."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from agent_node.accounting import TRANSFER_KINDS
from protocol import messages as m
from protocol.counters import Traffic, cpu_s, peak_rss_kib

#: Column of each transfer kind in ``sent`` and ``received``.
KIND = {k: i for i, k in enumerate(TRANSFER_KINDS)}
_TIMINGS = (("get_rtt_ms", "get_rtt"), ("answer_ms", "answer_wait"))


@dataclass
class Counters:
    """Transfer messages by episode and kind, the advice counters, and the footprint of this process.

    ``sent``, ``received``, ``advice_timeouts``, ``late_replies``, ``agent_steps`` cover the whole run (a resumed
    node restores them from its checkpoint); the times and latencies cover this process only.
    """

    episodes: int
    sent: np.ndarray = None  # (episodes, 3) int64
    received: np.ndarray = field(default_factory=lambda: np.zeros(len(TRANSFER_KINDS), dtype=np.int64))
    advice_timeouts: int = 0
    late_replies: int = 0
    agent_steps: int = 0  # steps in which this agent acted
    learner_s: float = 0.0  # CPU time of the main thread inside learner calls
    get_rtt: list[float] = field(default_factory=list)  # advice get: sent -> every queryable done (s)
    answer_wait: list[float] = field(default_factory=list)  # a query's arrival -> its answer (s), deferral included
    t_start: float = field(default_factory=time.perf_counter)
    cpu0: float = 0.0  # cpu_s() at the first observation

    _RUN_COUNTERS = ("advice_timeouts", "late_replies", "agent_steps")

    def __post_init__(self) -> None:
        if self.sent is None:
            self.sent = np.zeros((self.episodes, len(TRANSFER_KINDS)), dtype=np.int64)

    def timings(self) -> dict[str, float]:
        """Latency percentiles in ms: ``<latency>_p50``, ``_p90``, ``_max`` of each latency measured at least once."""
        out = {}
        for name, attr in _TIMINGS:
            values = getattr(self, attr)
            if values:
                v = np.asarray(values) * 1000.0
                out |= {f"{name}_p50": float(np.percentile(v, 50)), f"{name}_p90": float(np.percentile(v, 90)),
                        f"{name}_max": float(v.max())}
        return out

    def report(self, agent: int, traffic: Traffic, auto_switch: bool = False,
               switch_episode: int | None = None) -> m.Report:
        """The ``report`` message of this node, now (``switch_episode``: its own, under ``--switch-episode auto``)."""
        return m.Report(agent=agent, episodes=self.episodes, sent=self.sent.sum(0), sent_per_episode=self.sent,
                        received=self.received, rejected=dict(traffic.rejected), advice_timeouts=self.advice_timeouts,
                        late_replies=self.late_replies, env_messages=traffic.counts(), peak_rss_kib=peak_rss_kib(),
                        wall_s=time.perf_counter() - self.t_start, agent_steps=self.agent_steps,
                        learner_s=self.learner_s, cpu_s=cpu_s() - self.cpu0, timings=self.timings(),
                        auto_switch=auto_switch, switch_episode=switch_episode)

    def state(self, episodes_done: int) -> dict:
        """The run counters after ``episodes_done`` episodes, as arrays and ints (for a checkpoint)."""
        return {"sent": self.sent[:episodes_done].copy(), "received": self.received.copy()} | {
            name: getattr(self, name) for name in self._RUN_COUNTERS}

    def restore(self, state: dict, episodes_done: int) -> None:
        """Go on from :meth:`state` (its values as a checkpoint holds them: arrays, the ints 0-d arrays)."""
        self.sent[:episodes_done] = np.asarray(state["sent"])
        self.received[:] = np.asarray(state["received"])
        for name in self._RUN_COUNTERS:
            setattr(self, name, int(state[name]))
