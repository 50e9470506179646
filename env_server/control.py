"""The agents' messages to the env server checked against the run's configuration; a rejected one answered.

protocol/README.md, "Rejected messages": every rejected ``ready``, ``report``, ``act`` or ``eval_act`` on a key
that names an agent of the run is answered with an ``error`` on ``ctl/error/agent_<i>``. A rejected ``ready`` or
``report`` is fatal (the run aborts) when it can only be that agent's own message that is missing; a rejected
action is waited out (the agent's action may still come within the action timeout).
"""

from __future__ import annotations

from typing import Any, Callable

from agent_node.methods import Method
from protocol import messages as m
from protocol.counters import Traffic
from protocol.keys import Keys, agent_name, parse_agent


class RunAborted(RuntimeError):
    """The run cannot go on (an agent left, did not answer in time, or has another configuration)."""


class Control:
    """Every agent's accepted ``ready`` (``ready``) and final ``report`` (``reports``), by agent id.

    The run's configuration is the env server's (``cfg``, ``scenario``, ``method``): each ``ready`` is checked
    against it, before and after the run starts. ``started``: the ready barrier is over (the env server sets it).
    ``counted(i)``: what the env server itself counted of agent i (``agent_steps``, ``act_tx``), which its report
    must repeat. ``rejected_act[i]``: why the last action on agent i's key was rejected.
    """

    def __init__(self, n: int, ctx: m.Context, keys: Keys, traffic: Traffic, put: Callable[[str, m.Message], None],
                 cfg: Any, scenario: str, method: Method, counted: Callable[[int], dict[str, int]]) -> None:
        self.n, self.ctx, self.keys, self.traffic, self.put, self.cfg = n, ctx, keys, traffic, put, cfg
        self.scenario = scenario  # the env server's scenario name (with its overrides)
        self.method = method
        self.counted = counted
        self.ready: dict[int, m.Ready] = {}
        self.reports: dict[int, m.Report] = {}
        self.rejected_act: dict[int, str] = {}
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
        """Keep the first ready of each agent; :class:`~protocol.messages.MessageError` if its configuration is not
        the run's (the env server's scenario, episodes, seed, start and stop episode, method and switch episode)."""
        mismatch = self._mismatch(msg)
        if mismatch:
            raise m.MessageError(mismatch)
        self.ready.setdefault(msg.agent, msg)  # later ones: repeats, still on their way when the run started

    def _mismatch(self, msg: m.Ready) -> str | None:
        """Why ``msg``'s configuration is not the run's, or None."""
        i, cfg, method = agent_name(msg.agent), self.cfg, self.method
        if msg.start_episode != cfg.resume_episode:
            return (f"{i} starts at episode {msg.start_episode}, the env server at episode {cfg.resume_episode} "
                    f"(resumed from different checkpoints)")
        if (msg.stop_episode or msg.episodes) != cfg.end:
            return f"{i} stops before episode {msg.stop_episode or msg.episodes}, the env server before episode {cfg.end}"
        if (msg.scenario, msg.episodes, msg.seed) != (self.scenario, cfg.episodes, cfg.seed):
            return (f"{i} runs scenario {msg.scenario}, {msg.episodes} episodes, seed {msg.seed}; the env server runs "
                    f"{self.scenario}, {cfg.episodes} episodes, seed {cfg.seed}")
        if (msg.method, msg.switch_episode) != (method.name, method.announced_switch):
            return (f"{i} runs method {msg.method} (switch {msg.switch_episode}); the env server runs {method.name} "
                    f"(switch {method.switch_episode})")
        return None

    def _on_report(self, msg: m.Report, run_over: bool) -> None:
        """Keep an agent's report of the whole run, once it is over, if its counters are the env server's."""
        i = agent_name(msg.agent)
        if not run_over:
            raise m.MessageError(f"report of {i} before the last episode is over")
        if msg.agent in self.reports:
            raise m.MessageError(f"second report of {i}")
        if msg.episodes != self.cfg.episodes:
            raise m.MessageError(f"report of {i} for {msg.episodes} episodes; the run has {self.cfg.episodes}")
        if msg.auto_switch != self.method.auto:
            raise m.MessageError(f"report of {i} {'has' if msg.auto_switch else 'lacks'} a switch episode; the run's "
                                 f"switch episode is {self.method.switch_episode}")
        got = {"agent_steps": msg.agent_steps, "act_tx": msg.env_messages.get("act_tx", 0)}
        off = [f"{k} = {got[k]}" + (" (left out)" if k not in msg.env_messages and k != "agent_steps" else "")
               + f", the env server counted {v}" for k, v in self.counted(msg.agent).items() if got[k] != v]
        if off:
            raise m.MessageError(f"report of {i}: " + "; ".join(off))
        self.reports[msg.agent] = msg

    def reject_action(self, kind: str, key: str, reason: str) -> None:
        """Count a rejected ``act`` or ``eval_act`` and answer the agent its key names (if any): not fatal, the
        env server goes on waiting for that agent's action (its timeout names this reason)."""
        i = self._answer(kind, key, reason, fatal=False)
        if i is not None:
            self.rejected_act[i] = reason

    def _reject(self, kind: str, key: str, reason: str, run_over: bool) -> None:
        """Count a rejected ready or report and tell the agent its key names (if any) why, in an ``error``.

        Fatal (the run aborts) when it can only be the agent's own message that is missing: a ready before the
        run starts from an agent whose ready is not in, a report after the last episode from an agent whose
        report is not in."""
        i = parse_agent(self.keys.last_chunk(key))
        missing = i is not None and i not in (self.ready if kind == "ready" else self.reports)
        fatal = missing and (not self.started if kind == "ready" else run_over)
        if self._answer(kind, key, reason, fatal) is not None and fatal:
            raise RunAborted(m.rejection(kind, i, reason[:200]))

    def _answer(self, kind: str, key: str, reason: str, fatal: bool) -> int | None:
        """Count a rejected message; an ``error`` to the agent of the run that ``key`` names; that agent's id."""
        self.traffic.reject(kind, f"{reason} on {key}")
        i = parse_agent(self.keys.last_chunk(key))
        if i is None or i >= self.n:
            return None  # no agent of this run to tell
        self.put(self.keys.error(i), m.Error(i, kind, reason, fatal))
        return i
