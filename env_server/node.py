"""The env-server node: one MNT field stepped in lockstep with the agent nodes over Zenoh.

Per step t of episode e it publishes every agent's :class:`~protocol.messages.Observation`
(also to agents that are done: they still end the step and answer queries), waits for the
action of every active agent, steps the field and publishes the next observations and the
:class:`~protocol.messages.EnvState`. Layouts come from ``MNTBatch.reset([seed], e)``, the
same keyed draw as the sweep engine's. After the last episode it gathers every agent's
:class:`~protocol.messages.Report`, publishes :class:`~protocol.messages.Stop` and writes its
results (``env_results.json`` and ``episodes.npz``) for the launcher. With ``--eval-every K
--eval-episodes M`` it plays greedy evaluation episodes after training episodes K, 2K, ...
(:mod:`env_server.evaluation`); the agents need no option for it.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_node.methods import make_method, switch_episode_option
from env_server.evaluation import Evaluator, step_text
from env_server.mnt_core import MNTBatch, scenario_config, scenario_option
from protocol import evaluation
from protocol import messages as m
from protocol.constants import EXIT_CONFIG, EXIT_INTERRUPTED, EXIT_NODE_FAILED, EXIT_OK
from protocol.counters import Traffic, cpu_s, node_logger
from protocol.keys import ENV_NODE, Keys, agent_name, parse_agent
from protocol.node_cli import NodeOptions, node_parser, run_id_option, seed_option, stop_on_signals
from protocol.options import REQUIRED, check, given, option
from protocol.recording import OK, REJECTED, NullRecorder, field_of, open_recorder
from env_server.control import Control, RunAborted
from env_server.results import write_results
from protocol.checkpoint import Checkpoints
from protocol.run_files import ENV_PROCESS, checkpoint_due
from protocol.session import Inbox, Outlets, Sample, SessionError, TokenChange, Unreachable, node_session
from protocol.socket_bytes import SocketBytes



@dataclass(kw_only=True)
class EnvServerConfig(NodeOptions):
    scenario: str = scenario_option()
    method: str = option(REQUIRED, "the transfer method of the run (every agent's ready must name it)")
    switch_episode: int | str | None = switch_episode_option()
    episodes: int = option(REQUIRED, "training episodes of the run", min=1)
    seed: int = seed_option()
    run_id: str = run_id_option()
    # 15 agents importing torch on 2 cores take a while
    ready_timeout: float = option(300.0, "seconds to wait for every agent to be ready", above=0)
    action_timeout: float = option(60.0, "seconds to wait for the actions of one step", above=0)
    report_timeout: float = option(60.0, "seconds to wait for the agents' final reports", above=0)
    eval_every: int | None = evaluation.every_option()
    eval_episodes: int | None = evaluation.episodes_option()

    def __post_init__(self) -> None:
        check(self)
        evaluation.check_options(self.eval_every, self.eval_episodes)
        super().__post_init__()


class EnvServer:
    """Drives the episodes of one run."""

    def __init__(self, cfg: EnvServerConfig) -> None:
        self.cfg = cfg
        self.mnt = scenario_config(cfg.scenario, **cfg.env_overrides)
        self.n = self.mnt.n_agents
        self.ctx = m.Context.of(self.mnt)
        self.keys = Keys(cfg.run_id)
        self.method = make_method(cfg.method, cfg.episodes, cfg.switch_episode)
        self.env = MNTBatch(self.mnt, 1)
        self.log = node_logger(ENV_NODE)
        self.traffic = Traffic(self.log)
        self.inbox = Inbox()
        n, e = self.n, cfg.episodes
        self.outcomes = np.zeros((e, n), dtype=np.int8)
        self.steps = np.zeros(e, dtype=np.int64)
        self.agent_steps = np.zeros(e, dtype=np.int64)
        self.acts = np.zeros(n, dtype=np.int64)  # actions accepted from each agent in training episodes
        self.evals = Evaluator(cfg.eval_every, cfg.eval_episodes, e, n, self.keys)
        self.control = Control(self.n, self.ctx, self.keys, self.traffic, self._put, cfg, self.mnt.name, self.method,
                               self._counted)
        self.reason = "not started"  # the stop's reason, once there is one
        self.ready, self.reports = self.control.ready, self.control.reports
        self.alive: set[str] = set()
        self.episodes_done = 0
        self.t_start = time.perf_counter()
        self.loop_s = 0.0
        self.loop_cpu_s = 0.0
        self.startup_s = 0.0
        self._outlets: Outlets | None = None
        self.rec = NullRecorder()
        self.sockets = SocketBytes()  # sampled after every episode: the agents may leave before the end
        self._obs_keys = [self.keys.obs(i) for i in range(n)]
        self.checkpoints = Checkpoints(cfg.checkpoint_dir, ENV_PROCESS, self.log)
        if cfg.resume_episode:
            self._load_checkpoint(cfg.resume_episode)
        if cfg.out is not None:
            try:
                Path(cfg.out).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"--out {cfg.out}: {exc.strerror}") from None

    # ---------------------------------------------------------------- wiring
    def _put(self, key, msg: m.Message) -> None:
        payload = m.encode(msg)
        self._outlets.put(key, payload)
        self.traffic.tx[msg.TYPE] += 1
        self.rec.tx(key, msg.TYPE, payload)

    def _put_state(self, episode: int, step: int, reward: np.ndarray, final: bool) -> None:
        """Publish the :class:`~protocol.messages.EnvState` of ``step``; counted always, built only when it goes
        somewhere (a subscriber, e.g. a viewer, or the record): Zenoh would drop it unread otherwise."""
        if self.rec.path is None and not self._outlets.listened(self.keys.state):
            self.traffic.tx[m.EnvState.TYPE] += 1
            return
        env = self.env
        self._put(self.keys.state, m.EnvState(episode, step, env.pos[0], env.bearing[0], env.status[0], reward,
                                              env.target[0], env.mines[0], final))

    def _counted(self, i: int) -> dict[str, int]:
        """What agent ``i``'s report must count as the env server did: the actions it accepted from it."""
        return {"agent_steps": int(self.acts[i]), "act_tx": int(self.acts[i])}

    def _handle(self, item: Sample | TokenChange, expect_actions: dict[int, m.Action] | None = None,
                step_key: tuple | None = None, active: np.ndarray | None = None) -> None:
        """Process one inbox item and record it (rx) if it carries a message, marked as dropped or not."""
        if isinstance(item, TokenChange):
            self._on_token(item)
            return
        if self.rec.path is None:  # not recording: nothing to mark
            self._dispatch(item, expect_actions, step_key, active)
            return
        rejected = self.traffic.rejected.total()
        try:
            self._dispatch(item, expect_actions, step_key, active)
        finally:
            self.rec.rx(item.key, item.tag, item.payload, REJECTED if self.traffic.rejected.total() > rejected else OK)

    def _on_token(self, item: TokenChange) -> None:
        """An agent whose liveliness token goes away before its report is in aborts the run."""
        node = self.keys.last_chunk(item.key)
        if item.alive:
            self.alive.add(node)
            return
        self.alive.discard(node)
        i = node_index(node)
        if 0 <= i < self.n and (self.episodes_done < self.cfg.end or i not in self.reports):
            raise RunAborted(f"{node} left the run (its session closed or its process died)")

    def _dispatch(self, item: Sample, expect_actions: dict[int, m.Action] | None = None,
                  step_key: tuple | None = None, active: np.ndarray | None = None) -> None:
        """Process one message; actions of ``step_key`` for ``active`` agents go to ``expect_actions``."""
        tag, key, payload = item
        if tag in ("act", "eval_act"):
            try:
                msg = m.decode(payload, self.ctx, m.Action if tag == "act" else m.EvalAction)
                if parse_agent(self.keys.last_chunk(key)) != msg.agent:
                    raise m.MessageError(f"the key does not name the message's agent {msg.agent}")
            except m.MessageError as exc:
                self.control.reject_action(tag, key, str(exc))
                return
            self.traffic.rx[tag] += 1
            misplaced = self._misplaced(msg, expect_actions, step_key, active)
            if misplaced:
                self.control.reject_action(tag, key, misplaced)
            else:
                expect_actions[msg.agent] = msg
        elif tag in ("ready", "report"):
            self.control.receive(tag, key, payload, self.episodes_done == self.cfg.end)

    def _misplaced(self, msg: m.Action | m.EvalAction, expect_actions: dict[int, m.Action] | None,
                   step_key: tuple | None, active: np.ndarray | None) -> str | None:
        """Why the action ``msg`` is out of place now (None: it is the one expected)."""
        who = agent_name(msg.agent)
        got = (msg.episode, msg.step) if msg.TYPE == "act" else ("eval", msg.after, msg.episode, msg.step)
        if expect_actions is None or got != step_key:
            return f"action of {who} for {step_text(got)} when none is expected from it"
        if not active[msg.agent]:
            return f"{who} is done and sent an action"
        if msg.agent in expect_actions:
            return f"second action of {who} for {step_text(got)}"
        rule = self.method.sharing_rule_at(msg.episode)  # it shares its own transition of the step, or not
        announces = rule is not None and not rule.after_transition  # else it says so after the observation (skip)
        if msg.TYPE == "act" and msg.shared > int(announces):
            why = ("at most 1 experience" if announces else "nothing" if rule is None
                   else "after the observation (an exp or a skip), so its action announces nothing")
            return f"act: shared = {msg.shared}; {self.method.name} shares {why} in episode {msg.episode}"
        return None

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        cfg = self.cfg
        self.log.info("run %s: %s, %d episodes, seed %d; %s", cfg.run_id, self.mnt.name, cfg.episodes, cfg.seed,
                      ", ".join([f"listening on {e}" for e in cfg.listen] + [f"connecting to {e}" for e in cfg.connect]))
        code = EXIT_NODE_FAILED
        with node_session(cfg.listen, cfg.connect, cfg.mode, config_file=cfg.zenoh_config) as session:
            self.rec = open_recorder(cfg.record, ENV_PROCESS, cfg.run_id, cfg.__dict__, field_of(self.mnt), self.log)
            self._outlets = Outlets(session, [*self._obs_keys, *self.evals.obs_keys, self.keys.state])
            subs = [self.inbox.subscribe(session, self.keys.act(), "act"),
                    self.inbox.subscribe(session, self.keys.eval_act(), "eval_act"),
                    self.inbox.subscribe(session, self.keys.ready(), "ready"),
                    self.inbox.subscribe(session, self.keys.report(), "report"),
                    self.inbox.liveliness(session, self.keys.alive(), "alive")]
            token = session.liveliness().declare_token(self.keys.alive(ENV_NODE))
            t_loop = None
            try:
                self._wait_ready()
                self.startup_s = time.perf_counter() - self.t_start
                t_loop, cpu0 = time.perf_counter(), cpu_s()
                for episode in range(cfg.resume_episode, cfg.end):
                    self._play(episode)
                    self.sockets.sample()
                    if self.evals.follows(episode + 1):
                        self.evals.play(self.env, cfg.seed, episode + 1, self._put, self._wait_actions)
                    if checkpoint_due(cfg.checkpoint_every, episode + 1, cfg.end):
                        self._save_checkpoint(episode + 1)
                self.loop_s = time.perf_counter() - t_loop
                self.loop_cpu_s = cpu_s() - cpu0
                self._gather_reports()
                self.sockets.sample()
                self.reason = "finished"
                self._put(self.keys.stop, m.Stop(True, self.reason))
                code = EXIT_OK
            except RunAborted as exc:
                self.reason = str(exc)
                self.log.error("run aborted: %s", exc)
                self._put(self.keys.stop, m.Stop(False, self.reason))
            except KeyboardInterrupt:
                self.reason = "env server interrupted"
                self._put(self.keys.stop, m.Stop(False, self.reason))
                raise
            finally:
                if t_loop is not None and not self.loop_s:
                    self.loop_s = time.perf_counter() - t_loop
                write_results(self, code == EXIT_OK)
                time.sleep(0.05)  # let the stop message leave before the session closes
                token.undeclare()
                for s in subs:
                    s.undeclare()
                self.rec.close()
                self.sockets.write(cfg.out, ENV_PROCESS)  # the kernel's byte counts of this session's sockets
        return code

    def _wait_ready(self) -> None:
        """Wait until every agent is ready and has this run's configuration."""
        deadline = time.monotonic() + self.cfg.ready_timeout
        while len(self.ready) < self.n:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [agent_name(i) for i in range(self.n) if i not in self.ready]
                raise RunAborted(f"{', '.join(missing)} not ready within {self.cfg.ready_timeout:g} s")
            item = self.inbox.get(min(left, 0.5))
            if item is not None:
                self._handle(item)
        self.control.started = True
        self.log.info("all %d agents ready after %.2f s; method %s", self.n, time.perf_counter() - self.t_start,
                      self.method.name)

    def _publish(self, episode: int, step: int, reward: np.ndarray, final: bool, shared: np.ndarray,
                 acted: np.ndarray) -> None:
        """Every agent's observation of ``step`` (with ``shared``, the counts of step - 1 relayed, and ``acted``, who
        acted in it), then the state."""
        env = self.env
        obs, mask, feasible = env.observe()[0], env.action_mask()[0], env.feasible_mask()[0]
        status = env.status[0]
        for i, s in enumerate(status.tolist()):
            self._put(self._obs_keys[i], m.Observation(episode, step, i, obs[i], mask[i], feasible[i],
                                                       s == 0, final, reward[i], s, shared, acted))
        self._put_state(episode, step, reward, final)

    def _play(self, episode: int) -> None:
        env, n = self.env, self.n
        env.reset([self.cfg.seed], episode)
        step = 0
        self._publish(episode, step, np.zeros(n, np.float32), False, np.zeros(n, np.int64), np.zeros(n, bool))
        while not env.field_done[0]:
            active = env.active[0].copy()
            actions = self._wait_actions((episode, step), active)
            act = np.full((1, n), 2, dtype=np.int64)
            shared = np.zeros(n, np.int64)  # an agent that did not act shares nothing
            for i, a in actions.items():
                act[0, i], shared[i] = a.action, a.shared
            self.agent_steps[episode] += int(active.sum())
            self.acts += active
            reward = env.step(act)[0]
            step += 1
            self._publish(episode, step, reward, bool(env.field_done[0]), shared, active)
        self.outcomes[episode] = env.status[0]
        self.steps[episode] = step
        self.episodes_done = episode + 1
        self._put(self.keys.progress, m.Progress(episode, step, env.status[0], int(self.steps[: episode + 1].sum()),
                                                 time.perf_counter() - self.t_start))

    def _wait_actions(self, step_key: tuple, active: np.ndarray) -> dict[int, m.Message]:
        """The action of every ``active`` agent for ``step_key``: (episode, step), or ("eval", after, j, step)."""
        actions: dict[int, m.Message] = {}
        want = int(active.sum())
        rejected = self.control.rejected_act
        rejected.clear()  # the rejections of this step's wait
        deadline = time.monotonic() + self.cfg.action_timeout
        while len(actions) < want:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [i for i in np.flatnonzero(active).tolist() if i not in actions]
                why = "".join(f"; the last action on {agent_name(i)}'s key was rejected: {rejected[i]}"
                              for i in missing if i in rejected)
                raise RunAborted(f"no action from {', '.join(map(agent_name, missing))} for {step_text(step_key)} "
                                 f"within {self.cfg.action_timeout:g} s{why}")
            item = self.inbox.get(left)
            if item is not None:
                self._handle(item, actions, step_key, active)
        return actions

    def _gather_reports(self) -> None:
        deadline = time.monotonic() + self.cfg.report_timeout
        while len(self.reports) < self.n:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [agent_name(i) for i in range(self.n) if i not in self.reports]
                raise RunAborted(f"no final report from {', '.join(missing)} within {self.cfg.report_timeout:g} s")
            item = self.inbox.get(min(left, 0.5))
            if item is not None:
                self._handle(item)

    # ----------------------------------------------------------- checkpoints
    def _save_checkpoint(self, episodes_done: int) -> None:
        """Outcomes, step counts and message counters of the episodes so far, as plain arrays (one .npz)."""
        e = episodes_done
        self.checkpoints.save(e, {"episodes_done": np.array(e), "outcomes": self.outcomes[:e], "steps": self.steps[:e],
                                  "agent_steps": self.agent_steps[:e], "acts": self.acts,
                                  "counters": np.array(json.dumps(self.traffic.state()))} | self.evals.state())

    def _load_checkpoint(self, episodes_done: int) -> None:
        e = episodes_done

        def restore(state: dict) -> None:
            if state["outcomes"].shape != (e, self.n):
                raise ValueError(f"it holds outcomes of {state['outcomes'].shape[1]} agents, expected {self.n}")
            self.outcomes[:e], self.steps[:e], self.agent_steps[:e] = state["outcomes"], state["steps"], state["agent_steps"]
            self.acts[:] = state["acts"]
            self.traffic.restore(json.loads(str(state["counters"])))
            self.evals.restore(state, e)

        self.checkpoints.load(e, {"episodes_done": e}, restore)
        self.episodes_done = e

def node_index(name: str) -> int:
    return parse_agent(name) if parse_agent(name) is not None else -1


def build_parser() -> argparse.ArgumentParser:
    """``python -m env_server``, generated from :class:`EnvServerConfig`."""
    return node_parser(EnvServerConfig, "python -m env_server", "The MNT env-server node of a kth run; "
                       "--out gets env_results.json and episodes.npz.")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = node_logger(ENV_NODE)
    stop_on_signals()
    try:
        server = EnvServer(EnvServerConfig(**given(args, EnvServerConfig)))
    except ValueError as exc:
        log.error("configuration error: %s", exc)
        return EXIT_CONFIG
    try:
        return server.run()
    except Unreachable as exc:
        log.error("%s", exc)
        return EXIT_NODE_FAILED
    except SessionError as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        log.error("interrupted")
        return EXIT_INTERRUPTED
