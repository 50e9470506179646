"""The in-process sweep engine: S seeds x n agents of one method, batched in one process.

Every (seed, agent) learner is one row of a :class:`BatchedLearner`; the S fields are one
:class:`MNTBatch`. A step follows :mod:`agent_node.step_order`. Messages are not sent but counted:
each rule's decision is the same function call an agent node makes, and the engine wires its results through arrays in the
order an agent node receives them (own experience first, then by sender id).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

from agent_node import step_order as order
from agent_node import switching
from agent_node.accounting import TRANSFER_KINDS, receivers
from agent_node.learner import Answers, BatchedLearner, Incoming, LearnerConfig, Peers
from agent_node.methods import Method
from agent_node.policy import epsilon, greedy
from agent_node.replay import Transitions
from agent_node.transfer import TransferConfig
from env_server.mnt_core import MNTBatch, MNTConfig
from protocol.constants import N_ACTIONS, Outcome
from protocol.evaluation import LAYOUT_PURPOSE

_TARGET = int(Outcome.TARGET)


@dataclass
class EpisodeResult:
    """What one episode of every seed produced."""

    outcomes: np.ndarray  # (S, n) int8 Outcome of each agent
    messages: np.ndarray  # (S, 3) int64 transfer messages by kind (TRANSFER_KINDS order)
    deliveries: np.ndarray  # (S,) int64
    agent_steps: np.ndarray  # (S,) int64 steps of acting agents
    boosting: np.ndarray  # (S, n) bool: the agent played the episode in a switching method's second phase


#: The fields of :class:`EpisodeResult`, in order: what a backend's worker sends back per episode.
RESULT_FIELDS = tuple(f.name for f in fields(EpisodeResult))


class SweepEngine:
    """Runs episodes of one method for seeds ``seeds``, all batched."""

    def __init__(self, env_cfg: MNTConfig, method: Method, n_episodes: int, seeds,
                 learner_cfg: LearnerConfig | None = None, transfer_cfg: TransferConfig | None = None) -> None:
        self.env_cfg, self.method, self.n_episodes = env_cfg, method, n_episodes
        self.seeds = np.asarray(seeds, dtype=np.int64)
        self.learner_cfg = learner_cfg or LearnerConfig()
        s, n = len(self.seeds), env_cfg.n_agents
        self.env = MNTBatch(env_cfg, s)
        self.learner = BatchedLearner(
            self.learner_cfg, transfer_cfg or TransferConfig(), env_cfg.obs_dim,
            np.repeat(self.seeds, n), np.tile(np.arange(n), s), n, env_cfg.max_steps, method.sharing_rules,
            method.rule,
        )
        self._receivers = np.array([receivers(k, n) for k in TRANSFER_KINDS], dtype=np.int64)
        #: Per outcome: not bootstrapped from (--collision); indexed by status, cheaper than np.isin per step.
        self._terminal = np.isin(np.arange(len(Outcome)), env_cfg.terminal_outcomes)

    def state_dict(self) -> dict:
        """The learners' state (see :meth:`BatchedLearner.state_dict`)."""
        return self.learner.state_dict()

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`."""
        self.learner.load_state_dict(state)

    def run_block(self, first: int, stop: int, on_episode: Callable[[], None] = lambda: None) -> list[EpisodeResult]:
        """Episodes ``first .. stop - 1`` in order, calling ``on_episode`` after each."""
        results = []
        for e in range(first, stop):
            results.append(self.run_episode(e))
            on_episode()
        return results

    def worker_pids(self) -> list[int]:
        """No worker processes: the engine runs in this one."""
        return []

    def close(self) -> None:
        """Nothing to release (the interface of :class:`launch.sweep.backends.processes.ShardedEngine`)."""

    def run_episode(self, episode: int) -> EpisodeResult:
        """Play and learn one episode (0-based) in every seed's field."""
        env, learner, cfg = self.env, self.learner, self.learner_cfg
        s, n, dim = len(self.seeds), self.env_cfg.n_agents, self.env_cfg.obs_dim
        b = s * n
        phase = self.method.episode_phase(learner.rule_state, episode)
        boosting = self.method.boosting(learner.rule_state, episode, b)
        eps = epsilon(episode, self.n_episodes, cfg.eps_start, cfg.eps_end)
        env.reset(self.seeds, episode)
        learner.start_episode()
        # per row (and advisor), summed per seed after the episode: experiences, queries, replies, steps acted
        shared_n, asked_n, given_n = np.zeros(b, np.int64), np.zeros(b, np.int64), np.zeros((b, n), np.int64)
        acted_n = np.zeros(b, np.int64)
        step = 0
        obs, feasible, mask = env.sense()
        obs, feasible, mask = obs.reshape(b, dim), feasible.reshape(b, N_ACTIONS), mask.reshape(b, N_ACTIONS)
        while not env.field_done.all():
            active = env.active.reshape(b)
            acted_n += active
            decision, asking = order.decide_and_ask(learner, phase, obs, mask, active, episode, step, eps)
            answers = None
            if asking is not None:
                answers = self._answers(phase.advice, obs, mask, asking, decision.significance, episode, step)
                asked_n += asking
                given_n += answers.gives
            executed = order.adopt(learner, phase, decision, obs, mask, answers, episode, step)
            reward = env.step(executed.reshape(s, n)).reshape(b)
            status = env.status.reshape(b)
            next_obs, feasible, mask = env.sense()
            next_obs, feasible, mask = (next_obs.reshape(b, dim), feasible.reshape(b, N_ACTIONS),
                                        mask.reshape(b, N_ACTIONS))
            own = Transitions(obs, executed, reward, next_obs, feasible, self._terminal[status])
            incoming: list[Incoming] | Peers = []
            q_exec = order.executed_q(phase, decision, executed)
            if q_exec is not None:
                shared = order.share(learner, phase, q_exec, active, episode, own)
                shared_n += shared
                incoming = Peers(shared, own, q_exec, n)
            order.learn(learner, phase, own, active, incoming, active & (status == _TARGET), obs, episode, step)
            obs = next_obs  # the state does not change between the end of a step and the next observation
            step += 1
        if self.method.auto:
            switching.end_episode(self.method.rule, learner, episode)
        messages = np.stack([shared_n.reshape(s, n).sum(1), asked_n.reshape(s, n).sum(1),
                             given_n.reshape(s, n * n).sum(1)], axis=1)
        agent_steps = acted_n.reshape(s, n).sum(1)
        return EpisodeResult(env.status.copy(), messages, messages @ self._receivers, agent_steps,
                             boosting.reshape(s, n))

    def evaluate(self, n_episodes: int) -> np.ndarray:
        """(S, M, n) int8 outcomes of M greedy episodes on the evaluation layouts 0 .. M - 1.

        Epsilon 0 over the feasible actions, by the online networks only: no learning, no transfer,
        no learner state touched (``q_values`` is a pure forward pass). The field is reset by the next
        training episode.
        """
        env, learner = self.env, self.learner
        s, n, dim = len(self.seeds), self.env_cfg.n_agents, self.env_cfg.obs_dim
        out = np.empty((s, n_episodes, n), dtype=np.int8)
        for j in range(n_episodes):
            env.reset(self.seeds, j, LAYOUT_PURPOSE)
            while not env.field_done.all():
                mask = env.feasible_mask().reshape(s * n, N_ACTIONS) & env.active.reshape(s * n)[:, None]
                env.step(greedy(learner.q_values(env.observe().reshape(s * n, dim)), mask).reshape(s, n))
            out[:, j] = env.status
        return out

    def _answers(self, kind: str, obs: np.ndarray, mask: np.ndarray, asking: np.ndarray,
                 significance: np.ndarray, episode: int, step: int) -> Answers:
        """Every advisor's answer to every asking agent of its seed, as (B, n): row advisee, column advisor.

        All (advisor, advisee) pairs are answered in one call, each advisor network seeing one query
        observation per pair, as an agent node answers each query on its own; with the compiled step, the KT
        rule's answers are one kernel call.
        """
        if kind == "kt":
            compiled = self.learner.kt_answer_all(obs, mask, asking, significance, self.env_cfg.n_agents)
            if compiled is not None:
                return compiled
        return self._answers_by_pair(kind, obs, mask, asking, significance, episode, step)

    def _answers_by_pair(self, kind: str, obs: np.ndarray, mask: np.ndarray, asking: np.ndarray,
                         significance: np.ndarray, episode: int, step: int) -> Answers:
        """:meth:`_answers` by the learner's :meth:`~agent_node.learner.BatchedLearner.answer` on every (advisee,
        advisor) pair: any rule, any path (the numpy version of the compiled KT answers)."""
        learner, n = self.learner, self.env_cfg.n_agents
        b = len(asking)
        out = Answers.none(b, n)
        advisee = np.flatnonzero(asking)  # rows that ask
        if advisee.size == 0:
            return out
        seed_base = (advisee // n) * n
        pairs_advisee = np.repeat(advisee, n)
        pairs_advisor = (seed_base[:, None] + np.arange(n)).reshape(-1)
        keep = pairs_advisor != pairs_advisee
        pi, pj = pairs_advisee[keep], pairs_advisor[keep]
        ans = learner.answer(kind=kind, obs=obs[pi], mask=mask[pi], successes=learner.successes[pi],
                             significance=significance[pi], advisee=learner.agents[pi], valid=np.ones(pi.size, bool),
                             episode=episode, step=step, rows=pj)
        col = learner.agents[pj]
        for field in ("gives", "action", "successes", "significance"):
            getattr(out, field)[pi, col] = getattr(ans, field)
        return out
