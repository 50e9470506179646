"""The agents' control messages to the env server: each ``ready`` and ``report`` checked, a rejected one answered.

protocol/README.md, "Rejected messages": a rejected ``ready`` or ``report`` on a key that names an agent of the
run is answered with an ``error`` on ``ctl/error/agent_<i>``; it is fatal (the run aborts) when it can only be
that agent's own message that is missing.
"""

from __future__ import annotations

from typing import Any, Callable

from protocol import messages as m
from protocol.counters import Traffic
from protocol.keys import Keys, agent_name, parse_agent


class RunAborted(RuntimeError):
    """The run cannot go on (an agent left, did not answer in time, or has another configuration)."""


class Control:
    """Every agent's accepted ``ready`` (``ready``) and final ``report`` (``reports``), by agent id.

    ``started``: the ready barrier is over (the env server sets it); readies after it are not kept.
    """

    def __init__(self, n: int, ctx: m.Context, keys: Keys, traffic: Traffic, put: Callable[[str, m.Message], None],
                 cfg: Any, scenario: str) -> None:
        self.n, self.ctx, self.keys, self.traffic, self.put, self.cfg = n, ctx, keys, traffic, put, cfg
        self.scenario = scenario  # the env server's scenario name (with its overrides)
        self.ready: dict[int, m.Ready] = {}
        self.reports: dict[int, m.Report] = {}
        self.started = False

    def receive(self, tag: str, key: str, payload: bytes, run_over: bool) -> None:
        """A ``ready`` or ``report`` (``tag``) on ``key``; ``run_over``: the last episode is over.
        Raises :class:`RunAborted` after a fatal rejection."""
        try:
            msg = m.decode(payload, self.ctx, m.MESSAGE_TYPES[tag])
            if parse_agent(self.keys.last_chunk(key)) != msg.agent:
                raise m.MessageError(f"the key does not name the message's agent {msg.agent}")
            self.traffic.rx[tag] += 1
            if tag == "ready":
                self._on_ready(msg)
            else:
                self._on_report(msg, run_over)
        except m.MessageError as exc:
            self._reject(tag, key, str(exc), run_over)

    def _on_ready(self, msg: m.Ready) -> None:
        """Keep the first ready of each agent; :class:`~protocol.messages.MessageError` if its configuration
        is not the run's (the env server's scenario, episodes, seed, start and stop episode; the first ready's
        method)."""
        i, cfg = msg.agent, self.cfg
        if self.started or i in self.ready:
            return  # repeats of a ready that was already accepted, still on their way
        if msg.start_episode != cfg.resume_episode:
            raise m.MessageError(f"{agent_name(i)} starts at episode {msg.start_episode}, the env server at episode "
                                 f"{cfg.resume_episode} (resumed from different checkpoints)")
        if (msg.stop_episode or msg.episodes) != cfg.end:
            raise m.MessageError(f"{agent_name(i)} stops before episode {msg.stop_episode or msg.episodes}, the env "
                                 f"server before episode {cfg.end}")
        if (msg.scenario, msg.episodes, msg.seed) != (self.scenario, cfg.episodes, cfg.seed):
            raise m.MessageError(
                f"{agent_name(i)} runs scenario {msg.scenario}, {msg.episodes} episodes, seed {msg.seed}; the env "
                f"server runs {self.scenario}, {cfg.episodes} episodes, seed {cfg.seed}")
        first = next(iter(self.ready.values()), None)
        if first is not None and (msg.method, msg.switch_episode) != (first.method, first.switch_episode):
            raise m.MessageError(f"{agent_name(i)} runs method {msg.method} (switch {msg.switch_episode}), "
                                 f"{agent_name(first.agent)} runs {first.method} (switch {first.switch_episode})")
        self.ready[i] = msg

    def _on_report(self, msg: m.Report, run_over: bool) -> None:
        """Keep an agent's report of the whole run, once it is over."""
        if not run_over:
            raise m.MessageError(f"report of {agent_name(msg.agent)} before the last episode is over")
        if msg.agent in self.reports:
            raise m.MessageError(f"second report of {agent_name(msg.agent)}")
        if msg.episodes != self.cfg.episodes:
            raise m.MessageError(f"report of {agent_name(msg.agent)} for {msg.episodes} episodes; the run has "
                                 f"{self.cfg.episodes}")
        self.reports[msg.agent] = msg

    def _reject(self, kind: str, key: str, reason: str, run_over: bool) -> None:
        """Count a rejected ready or report and tell the agent its key names (if any) why, in an ``error``.

        Fatal (the run aborts) when it can only be the agent's own message that is missing: a ready before the
        run starts, a report after the last episode from an agent whose report is not in."""
        self.traffic.reject(kind, f"{reason} on {key}")
        i = parse_agent(self.keys.last_chunk(key))
        if i is None or i >= self.n:
            return  # no agent of this run to tell
        fatal = not self.started if kind == "ready" else run_over and i not in self.reports
        self.put(self.keys.error(i), m.Error(i, kind, reason, fatal))
        if fatal:
            raise RunAborted(f"the {kind} of {agent_name(i)} was rejected: {reason[:200]}")
