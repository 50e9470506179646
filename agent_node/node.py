"""The agent node: one learner (a :class:`BatchedLearner` of one row) in its own process, over Zenoh.

One job per module: this one holds the node's options, its main loop (ready, timeouts, what comes in,
checkpoints, the final report) and its command line; the step order is :mod:`agent_node.steps`, the advice
gets and answers :mod:`agent_node.advice`, the greedy evaluation steps :mod:`agent_node.evaluation`, the
Zenoh side :mod:`agent_node.wiring`, the report's counters :mod:`agent_node.counters`. All Zenoh callbacks only enqueue; the main thread does all the work.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_node.advice import Advisor, Asker, GetDone, Reply, ReplyError
from agent_node.counters import Counters
from agent_node.evaluation import Evaluator
from agent_node.steps import Steps
from agent_node.timed import TimedLearner
from agent_node.wiring import Wiring
from agent_node.methods import switch_episode_option
from env_server.mnt_core import scenario_config, scenario_option
from protocol import messages as m
from protocol.checkpoint import Checkpoints
from protocol.constants import (EXIT_CONFIG, EXIT_INTERRUPTED, EXIT_NODE_FAILED, EXIT_OK, EXIT_REJECTED,
                                EXIT_STOPPED)
from protocol.counters import node_logger
from protocol.keys import Keys, agent_name
from protocol.node_cli import (NodeOptions, node_parser, query_timeout_option, run_id_option, seed_option,
                               step_timeout_option, stop_on_signals)
from protocol.options import REQUIRED, check, given, option
from protocol.recording import LATE, OK, REJECTED, field_of
from protocol.run_files import checkpoint_due, write_json
from protocol.session import QueryItem, Sample, SessionError, TokenChange, Unreachable, node_session
from protocol.socket_bytes import SocketBytes

#: The prefix of the learner's arrays in a checkpoint.
_LEARNER = "learner."


class NodeFailure(RuntimeError):
    """The node cannot go on; the message says what it waited for."""


class NodeRejected(NodeFailure):
    """The env server rejected this node's ready or report (an ``error`` with ``fatal``): the run is aborted."""


@dataclass(kw_only=True)
class AgentNodeConfig(NodeOptions):
    agent: int = option(REQUIRED, "agent id, 0-based", min=0)
    scenario: str = scenario_option()
    method: str = option(REQUIRED, "the transfer method")
    episodes: int = option(REQUIRED, "training episodes of the run", min=1)
    seed: int = seed_option()
    run_id: str = run_id_option()
    switch_episode: int | str | None = switch_episode_option()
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


class AgentNode:
    """One learner of a run: the step loop (its Zenoh side is :class:`Wiring`, its advice :mod:`agent_node.advice`)."""

    def __init__(self, cfg: AgentNodeConfig) -> None:
        from agent_node.learner import BatchedLearner, LearnerConfig
        from agent_node.methods import check_auto_options, check_transfer_options, make_method
        from agent_node.transfer import TransferConfig

        self.cfg = cfg
        self.mnt = scenario_config(cfg.scenario, **cfg.env_overrides)
        self.n = self.mnt.n_agents
        if not 0 <= cfg.agent < self.n:
            raise ValueError(f"--agent {cfg.agent} is not an agent of {self.mnt.name} (0..{self.n - 1})")
        self.i = cfg.agent
        self.name = agent_name(cfg.agent)
        try:
            self.learner_cfg, transfer_cfg = LearnerConfig(**cfg.learner), TransferConfig(**cfg.transfer)
        except TypeError as exc:
            raise ValueError(f"--learner / --transfer: {exc}") from None
        self.method = make_method(cfg.method, cfg.episodes, cfg.switch_episode, transfer_cfg)
        check_auto_options(cfg.switch_episode, cfg.transfer)
        check_transfer_options([cfg.method], cfg.transfer)
        self.counters = Counters(cfg.episodes)
        self.learner = TimedLearner(BatchedLearner(
            self.learner_cfg, transfer_cfg, self.mnt.obs_dim, np.array([cfg.seed], dtype=np.int64),
            np.array([cfg.agent], dtype=np.int64), self.n, self.mnt.max_steps, self.method.sharing_rules,
            self.method.rule), self.counters)
        if self.learner.path == "torch":  # only then is torch imported (agent_node/qnet_torch.py)
            import torch

            torch.set_num_threads(1)
        self.log = node_logger(self.name)
        self.wire = Wiring(self.i, Keys(cfg.run_id), m.Context.of(self.mnt), cfg.episodes, self.log)
        self.asker = Asker(self.wire, self.counters, self.n, cfg.query_timeout)
        self.advisor = Advisor(self.wire, self.counters, self.learner, self.method)
        self.checkpoints = Checkpoints(cfg.checkpoint_dir, self.name, self.log)
        self.steps = Steps(self.wire, self.learner, self.counters, self.asker, self.advisor, self.method, self.n,
                           cfg.episodes, self.learner_cfg, self.mnt.terminal_outcomes, self._episode_ended)
        self.evaluator = Evaluator(self.wire, self.steps, self.learner)
        self.finished = False  # final report sent
        self.sockets = SocketBytes()
        self.stop: m.Stop | None = None
        self._env_gone_at: float | None = None
        self._warned: set[str] = set()  # kinds of non-fatal errors logged
        if cfg.resume_episode:
            self._load_checkpoint(cfg.resume_episode)

    def run(self) -> int:
        cfg = self.cfg
        self.log.info("%s of run %s: %s, %s, %d episodes, seed %d", self.name, cfg.run_id, self.mnt.name,
                      self.method.name + (f" (its own switch, {self.method.rule.name})" if self.method.auto
                                          else f" (switch at episode {self.method.switch_episode})"
                                          if self.method.switch_episode is not None else ""), cfg.episodes, cfg.seed)
        with node_session(cfg.listen, cfg.connect, cfg.mode, config_file=cfg.zenoh_config) as session:
            try:
                self.wire.open(session, cfg.record, cfg.run_id, cfg.__dict__, field_of(self.mnt))
                return self._loop()
            finally:
                self.wire.close()
                self.sockets.write(cfg.out, self.name)  # the kernel's byte counts of this session's sockets

    # ============================================================= main loop
    def _loop(self) -> int:
        last_ready = 0.0
        while True:
            self.steps.advance()
            while self.evaluator.answer_ready():  # only between training steps; then training may go on
                self.steps.advance()
            if self.stop is not None and (self.finished or not self.stop.ok):
                if self.stop.ok:
                    self.log.info("run finished; %.1f s", time.perf_counter() - self.counters.t_start)
                    return EXIT_OK
                self._drain(0.5)  # an error answer sent before the stop may come in after it (another subscriber)
                if m.rejected_agent(self.stop.reason) == self.i:  # its error has not come: the stop says it all
                    raise NodeRejected(f"the env server rejected this node's message: {self.stop.reason}")
                self.log.error("the env server stopped the run: %s", self.stop.reason)
                return EXIT_STOPPED
            now = time.monotonic()
            if not self.steps.started and now - last_ready >= 0.5:
                self.wire.put(self.wire.keys.ready(self.i), m.Ready(
                    agent=self.i, scenario=self.mnt.name, method=self.method.name,
                    switch_episode=self.method.announced_switch, episodes=self.cfg.episodes, seed=self.cfg.seed,
                    pid=os.getpid(), host=socket.gethostname(), start_episode=self.cfg.resume_episode,
                    stop_episode=self.cfg.stop_episode))
                last_ready = now
            self._check_timeout(now)
            item = self.wire.inbox.get(0.25 if not self.steps.started else 0.5)
            if item is not None:
                self._receive(item)

    def _drain(self, grace: float) -> None:
        """Receive what comes in within ``grace`` seconds (a fatal error among it raises :class:`NodeRejected`)."""
        deadline = time.monotonic() + grace
        while (item := self.wire.inbox.get(max(0.0, deadline - time.monotonic()))) is not None:
            self._receive(item)

    def _check_timeout(self, now: float) -> None:
        steps, cfg = self.steps, self.cfg
        waited = now - steps.waiting_since
        if self.asker.get is not None:
            if waited > cfg.query_timeout + 10.0:
                raise NodeFailure(f"the advice query of episode {steps.own.episode} step {steps.own.step} never "
                                  f"finished ({waited:.0f} s)")
        elif steps.ending is not None:
            if waited > cfg.step_timeout:
                own, obs, _ = steps.ending
                raise NodeFailure(f"waited {waited:.0f} s for {steps.missing(own, obs)} of "
                                  f"episode {own.episode} step {own.step}")
        elif not steps.started:
            if waited > cfg.start_timeout:
                raise NodeFailure(f"the env server did not start the run within {cfg.start_timeout:g} s")
        elif self.finished:
            if self._env_gone_at is not None and now - self._env_gone_at > 2.0:
                raise NodeFailure("the env server left the run without a stop message")
            if waited > cfg.stop_timeout:
                raise NodeFailure(f"no stop from the env server within {cfg.stop_timeout:g} s of the final report")
        elif waited > cfg.step_timeout:
            raise NodeFailure(f"no observation for episode {self.wire.cursor[0]} step {self.wire.cursor[1]} within "
                              f"{cfg.step_timeout:g} s")

    # ============================================================ receiving
    def _receive(self, item) -> None:
        """Dispatch an inbox item and record it (rx) if it carries a message, marked as dropped or not."""
        if isinstance(item, Reply):
            msg_type = "reply"
        elif isinstance(item, (Sample, QueryItem)):
            msg_type = item.tag
        else:
            self._dispatch(item)
            return
        if self.wire.rec.path is None:  # not recording: nothing to mark
            self._dispatch(item)
            return
        traffic, counters = self.wire.traffic, self.counters
        rejected, late = traffic.rejected.total(), counters.late_replies
        try:
            self._dispatch(item)
        finally:
            status = REJECTED if traffic.rejected.total() > rejected else LATE if counters.late_replies > late else OK
            self.wire.rec.rx(item.key, msg_type, item.payload, status)

    def _dispatch(self, item) -> None:
        match item:
            case QueryItem():
                self.advisor.on_query(item)
            case Reply():
                self.asker.on_reply(item)
            case ReplyError():
                self.asker.on_error(item)
            case GetDone():
                self.asker.on_done(item)
            case TokenChange():
                if not item.alive and self.stop is None:
                    if not self.finished:
                        raise NodeFailure("the env server left the run (its session closed or its process died)")
                    self._env_gone_at = time.monotonic()  # the stop may still be on its way
            case Sample(tag="obs"):
                msg = self.wire.decode(m.Observation, item.key, item.payload)
                if msg is not None:
                    if msg.agent != self.i:
                        self.wire.traffic.reject("obs", f"observation of agent_{msg.agent} on {item.key}")
                    else:
                        self.steps.observations.append(msg)
            case Sample(tag="exp" | "skip"):
                self.steps.on_experience(item)
            case Sample(tag="eval_obs"):
                self.evaluator.on_sample(item)
            case Sample(tag="stop"):
                msg = self.wire.decode(m.Stop, item.key, item.payload)
                if msg is not None:
                    self.stop = msg
            case Sample(tag="error"):
                self._on_error(item)

    def _on_error(self, item: Sample) -> None:
        """The env server rejected a ready or report in this agent's name: fatal ones end the node."""
        msg = self.wire.decode(m.Error, item.key, item.payload)
        if msg is None:
            return
        if msg.agent != self.i:
            self.wire.traffic.reject("error", f"error for agent_{msg.agent} on {item.key}")
        elif msg.fatal:
            raise NodeRejected(f"the env server rejected this node's {msg.about}: {msg.reason}")
        elif msg.about not in self._warned:
            self._warned.add(msg.about)
            self.log.warning("the env server rejected a %s in this node's name (%s); not fatal, the run goes on; "
                             "further such errors are counted, not logged", msg.about, msg.reason)

    # =========================================================== checkpoints
    def _save_checkpoint(self, episodes_done: int) -> None:
        """The learner (networks, replay buffer, transfer state: ``learner.<key>``), this node's counters and its
        traffic counts (JSON), plain arrays only. Plain SGD keeps no optimizer state, and every random draw is
        keyed by (seed, agent, episode, step), so the episode count is the whole random state."""
        state = {"episodes_done": episodes_done, "agent": self.i, "method": self.method.name, "seed": self.cfg.seed,
                 "traffic": json.dumps(self.wire.traffic.state())} | self.counters.state(episodes_done)
        state |= {_LEARNER + k: v for k, v in self.learner.state_dict().items()}
        self.checkpoints.save(episodes_done, state)

    def _load_checkpoint(self, episodes_done: int) -> None:
        def restore(state: dict) -> None:
            self.learner.load_state_dict({k[len(_LEARNER):]: v for k, v in state.items() if k.startswith(_LEARNER)})
            self.counters.restore(state, episodes_done)
            self.wire.traffic.restore(json.loads(str(state["traffic"])))

        self.checkpoints.load(episodes_done, {"episodes_done": episodes_done, "agent": self.i,
                                              "method": self.method.name, "seed": self.cfg.seed}, restore)
        self.wire.cursor = (episodes_done, 0)

    # ================================================================= end
    def _episode_ended(self, episodes_done: int) -> None:
        self.sockets.sample()
        if episodes_done == self.cfg.end:
            self._finish()
        elif checkpoint_due(self.cfg.checkpoint_every, episodes_done, self.cfg.end):
            self._save_checkpoint(episodes_done)

    def report(self) -> m.Report:
        return self.counters.report(self.i, self.wire.traffic, self.method.auto, self._switch_episode())

    def _finish(self) -> None:
        self.finished = True
        self.steps.progress()
        rep = self.report()
        self.wire.put(self.wire.keys.report(self.i), rep)
        if self.cfg.out is not None:
            from env_server.results import report_dict

            out = Path(self.cfg.out)
            out.mkdir(parents=True, exist_ok=True)
            write_json(out / f"{self.name}.json", report_dict(rep) | {
                "agent": self.name, "pid": os.getpid(), "learner_path": self.learner.path,
                "torch_imported": "torch" in sys.modules})

    def _switch_episode(self) -> int | None:
        """With ``--switch-episode auto``: this agent's first episode of the Boosting phase (None: it never
        switched, or the switch is fixed)."""
        if not self.method.auto:
            return None
        from agent_node import switching

        e = int(switching.switch_episodes(self.learner.rule_state)[0])
        return e if e >= 0 else None


def build_parser() -> argparse.ArgumentParser:
    """``python -m agent_node``, generated from :class:`AgentNodeConfig`."""
    return node_parser(AgentNodeConfig, "python -m agent_node", "One learner node of a kth run; --out gets "
                       "agent_<i>.json (this node's report).")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = node_logger(f"agent_{args.agent}")
    stop_on_signals()
    try:
        node = AgentNode(AgentNodeConfig(**given(args, AgentNodeConfig)))
    except ValueError as exc:
        log.error("configuration error: %s", exc)
        return EXIT_CONFIG
    try:
        return node.run()
    except Unreachable as exc:
        log.error("%s", exc)
        return EXIT_NODE_FAILED
    except SessionError as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    except NodeRejected as exc:
        log.error("%s", exc)
        return EXIT_REJECTED
    except NodeFailure as exc:
        log.error("%s", exc)
        return EXIT_NODE_FAILED
    except KeyboardInterrupt:
        log.error("interrupted")
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
