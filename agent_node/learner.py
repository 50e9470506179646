"""The I-DQN learner every method shares (docs/spec.md section 2), batched over learners.

Row b of every array is one learner, keyed by ``(seeds[b], agents[b])``. The sweep engine
holds all (seed, agent) learners in one instance; an agent node holds one row. A step
calls, in the order of :mod:`agent_node.step_order`: :meth:`decide`; for advice, :meth:`ask`
(advisee), :meth:`answer` (advisors, once per query) and :meth:`adopt` (advisee); after the
environment step, :meth:`share`; then :meth:`end_step` with the step's own and received experiences.
The rules themselves are in :mod:`agent_node.advising` and :mod:`agent_node.sharing`.

Step timing (docs/spec.md section 4): every decision and answer in step t uses the state as it
stood at the end of step t-1. State that step t changes (``M``, visit counts, the give
budget, counters, networks) is staged and committed in :meth:`end_step`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent_node import kernel, switching, transfer
from agent_node.advising import advice_rule
from agent_node.config import LearnerConfig, check_together
from agent_node.decisions import Answers, Decision
from agent_node.methods import Phase
from agent_node.policy import epsilon_greedy, greedy
from agent_node.qnet import QNet, init_qnet
from agent_node.replay import ReplayBuffer, Transitions
from agent_node.sharing import SharingRule, sharing_rule
from agent_node.switching import SwitchRule
from agent_node.visits import VisitCounts
from protocol.keyed_random import Purpose, uniforms

__all__ = ["Answers", "BatchedLearner", "Decision", "Incoming", "LearnerConfig", "VisitCounts"]


@dataclass
class Incoming:
    """Experiences received from one sender per receiving row, in sender-id order."""

    sender: np.ndarray  # (B,) int64 agent id of the sender
    valid: np.ndarray  # (B,) bool: row b received one from this sender
    transitions: Transitions
    q: np.ndarray  # (B,) float64: the Q the sender attached (Eq. 12 slot)


@dataclass
class Peers:
    """The experiences every row receives from the other rows of its seed, in the sweep engine's wiring (rows of
    seeds of ``n`` agents, agent ids in row order): the transitions ``own`` of the rows that ``shared``, each with
    its Q ``q``."""

    shared: np.ndarray  # (B,) bool: row b broadcast its transition this step
    own: Transitions
    q: np.ndarray  # (B,) float64: the Q each row attaches (Eq. 12 slot)
    n: int

    def incoming(self, agents: np.ndarray) -> list[Incoming]:
        """The same as :class:`Incoming` by sender id, for rows of agent ids ``agents``."""
        rows = np.arange(len(self.shared))
        out = []
        for j in range(self.n):
            src = (rows // self.n) * self.n + j  # the row of agent j in row b's seed
            out.append(Incoming(np.full(len(rows), j), self.shared[src] & (agents != j), self.own.take(src),
                                self.q[src]))
        return out


class BatchedLearner:
    """B independent I-DQN learners and their transfer state."""

    def __init__(
        self,
        cfg: LearnerConfig,
        transfer_cfg: transfer.TransferConfig,
        obs_dim: int,
        seeds: np.ndarray,
        agents: np.ndarray,
        n_agents: int,
        steps_per_episode: int = 30,
        sharing_rules: Sequence[SharingRule] = (),
        switch_rule: SwitchRule | None = None,
    ) -> None:
        check_together(cfg, transfer_cfg)
        self.cfg, self.transfer_cfg = cfg, transfer_cfg
        self.steps_per_episode = steps_per_episode
        self.seeds = np.asarray(seeds, dtype=np.int64)
        self.agents = np.asarray(agents, dtype=np.int64)
        self.n_agents = n_agents
        b = len(self.seeds)
        self.online: QNet = init_qnet(self.seeds, self.agents, obs_dim, cfg.hidden)
        self.target: QNet = self.online.clone()
        self._kernel = kernel.for_shape(cfg.hidden, cfg.batch_size, obs_dim)
        self._step = kernel.step_for(self._kernel)  # the kernel's compiled step around the update, or None
        self.buffer = ReplayBuffer(b, cfg.buffer_size, obs_dim, self._step)
        #: The Boosting window (--boost-learning window): own transitions from the switch episode on.
        self.window = ReplayBuffer(b, transfer_cfg.boost_window, obs_dim, self._step) \
            if transfer_cfg.boost_learning == "window" else None
        self._all_rows = np.arange(b, dtype=np.int64)
        self._torch = None
        if self._kernel is None:  # the torch path; importing it imports torch, which the kernel path never does
            from agent_node import qnet_torch

            self._torch = qnet_torch
        #: The learner step in use: ``"c"`` (the compiled kernel) or ``"torch"``.
        self.path = "torch" if self._kernel is None else "c"
        self.tau = np.zeros(b, dtype=np.int64)  # learning steps (updates made)
        self.successes = np.zeros(b, dtype=np.int64)  # l: episodes that reached the target
        self.max_q = np.zeros(b, dtype=np.float64)  # M: largest own chosen Q so far
        self.q_slots = np.zeros((b, n_agents), dtype=np.float64)  # Eq. 12: latest Q heard per sender
        self.visits = VisitCounts(b)
        self.ask_budget = np.full(b, transfer_cfg.adhoc_ask_budget, dtype=np.int64)
        self.give_budget = np.full(b, transfer_cfg.adhoc_give_budget, dtype=np.int64)
        self.advised: list[set[bytes]] = [set() for _ in range(b)]  # AdHoc: states advised this episode
        self._pending_max_q = self.max_q.copy()
        self._pending_given = np.zeros(b, dtype=np.int64)
        self._given_staged = False  # stage_given was called this step
        self._keys: list[bytes] | None = None
        self._draws: dict[int, object] = {}  # purpose -> (T, B, count) draws of episode self._draws[-1]
        #: The state of the run's sharing rules, "<rule>.<name>" -> (B, ...) array (saved in checkpoints).
        self.rule_state: dict[str, np.ndarray] = {}
        for rule in sharing_rules:
            self.rule_state |= {f"{rule.name}.{k}": v for k, v in rule.state(b, transfer_cfg).items()}
        if switch_rule is not None:  # --switch-episode auto: each row's own switch (agent_node/switching.py)
            self.rule_state |= switching.initial_state(switch_rule, b)

    @property
    def compiled_step(self):
        """The kernel's compiled step around the update (decide, stores, transfer arithmetic), or None: the numpy
        step (for the transfer rules, which take the same path as the learner)."""
        return self._step

    # ------------------------------------------------------------- checkpoints
    _ARRAYS = ("tau", "successes", "max_q", "q_slots", "ask_budget", "give_budget")

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything that evolves, as numpy arrays (the learner's own, not copies: save them before it goes on).

        Valid between episodes, when no staged state is pending. A sweep stores it as tensors
        (:mod:`launch.sweep.state_file`), an agent node in its ``.npz`` checkpoint.
        """
        state = {f"online.{i}": a for i, a in enumerate(self.online.arrays())}
        state |= {f"target.{i}": a for i, a in enumerate(self.target.arrays())}
        for name, buf in self._buffers():
            state |= {f"{name}.data": buf.data, f"{name}.size": buf.size, f"{name}.ptr": buf.ptr}
        state |= {name: getattr(self, name) for name in self._ARRAYS} | self.rule_state
        return state | self.visits.to_arrays(self.buffer.obs_dim)

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state_dict` of a learner built with the same configuration (arrays of its shapes).

        Raises ValueError for a non-finite weight or stored float (a corrupted checkpoint): the
        learner (either path) assumes finite inputs and would otherwise spread NaN/inf silently.
        """
        for key in ("buffer.data", "max_q", "q_slots", *(f"{p}.{i}" for p in ("online", "target") for i in range(6))):
            if not np.isfinite(state[key]).all():
                raise ValueError(f"non-finite values in {key}")
        for net, prefix in ((self.online, "online"), (self.target, "target")):
            for i, a in enumerate(net.arrays()):
                np.copyto(a, _same_shape(a, state, f"{prefix}.{i}"))
        for name, buf in self._buffers():
            np.copyto(buf.data, _same_shape(buf.data, state, f"{name}.data"))
            buf.size = _same_shape(buf.size, state, f"{name}.size").astype(np.int64)
            buf.ptr = _same_shape(buf.ptr, state, f"{name}.ptr").astype(np.int64)
        for name in self._ARRAYS:
            mine = getattr(self, name)
            setattr(self, name, _same_shape(mine, state, name).astype(mine.dtype))
        for key, mine in self.rule_state.items():
            np.copyto(mine, _same_shape(mine, state, key))
        self._pending_max_q = self.max_q.copy()
        self.visits.load_arrays(np.asarray(state["visit_rows"]), np.asarray(state["visit_obs"]),
                                np.asarray(state["visit_counts"]))

    def _buffers(self) -> list[tuple[str, ReplayBuffer]]:
        return [("buffer", self.buffer)] + ([("window", self.window)] if self.window is not None else [])

    @staticmethod
    def concat_states(states: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """One :meth:`state_dict` of the rows of ``states`` one after another (shards of one batch, in order)."""
        out: dict[str, np.ndarray] = {}
        offsets = np.cumsum([0] + [len(s["tau"]) for s in states[:-1]])
        for key in states[0]:
            parts = [s[key] for s in states]
            if key == "visit_rows":
                parts = [p + int(off) for p, off in zip(parts, offsets)]
            out[key] = np.concatenate(parts)
        return out

    @staticmethod
    def slice_state(state: dict[str, np.ndarray], start: int, stop: int) -> dict[str, np.ndarray]:
        """The :meth:`state_dict` of rows ``start .. stop - 1`` of ``state``."""
        keep = (state["visit_rows"] >= start) & (state["visit_rows"] < stop)
        out = {}
        for key, value in state.items():
            if key.endswith(".data"):  # a replay buffer (or the Boosting window): capacity rows per learner
                capacity = len(value) // len(state["tau"])
                out[key] = value[start * capacity : stop * capacity]
            elif key == "visit_rows":
                out[key] = value[keep] - start
            elif key.startswith("visit_"):
                out[key] = value[keep]
            else:
                out[key] = value[start:stop]
        return out

    # ------------------------------------------------------------------ acting
    def q_values(self, obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Q(o, .) for ``obs[k]`` (K, D) by the online network of row k (or of row ``rows[k]``) -> (K, 5) float32.

        Every network sees one observation per call (the per-slice shape both runtimes use).
        """
        if self._kernel is not None:
            index = self._all_rows if rows is None else np.asarray(rows, dtype=np.int64)
            q = np.empty((len(index), 5), dtype=np.float32)
            self._kernel.forward(self.online.arrays(), index, np.ascontiguousarray(obs, dtype=np.float32), q)
            return q
        net = self.online if rows is None else self._torch.select(self.online, np.asarray(rows, dtype=np.int64))
        return self._torch.q_values(net, obs)

    def start_episode(self) -> None:
        """Forget which states were advised this episode (AdHoc: at most once per state per episode)."""
        for s in self.advised:
            s.clear()
        self._draws.clear()

    def draw(self, purpose: Purpose, episode: int, step: int, count: int) -> np.ndarray:
        """(B, count) keyed uniforms at (seed, agent, episode, step, purpose).

        The whole episode's draws of a purpose are made at its first use (the same numbers, one call).
        """
        if step >= self.steps_per_episode:
            return uniforms(self.seeds, self.agents, episode, step, purpose, count)
        table = self._draws.get(purpose)
        if table is None or table.shape[-1] != count or self._draws.get(-1) != episode:
            if self._draws.get(-1) != episode:
                self._draws = {-1: episode}
            if self._step is not None:  # the same numbers, in one call
                table = np.empty((self.steps_per_episode, len(self.seeds), count))
                self._step.uniforms(self.seeds, self.agents, episode, int(purpose), table)
            else:
                steps = np.arange(self.steps_per_episode)[:, None]
                table = uniforms(self.seeds[None, :], self.agents[None, :], episode, steps, purpose, count)
            self._draws[purpose] = table
        return table[step]

    def decide(self, obs: np.ndarray, mask: np.ndarray, active: np.ndarray, episode: int, step: int,
               eps: float) -> Decision:
        """Own epsilon-greedy choice; stages ``M = max(M, Q(o, a_own))`` and ``h = Q(o, a_own) / M``."""
        u = self.draw(Purpose.EXPLORE, episode, step, 2)
        self._keys = None
        if self._step is not None:  # the same, row by row in one call
            b = len(self.tau)
            d = Decision(np.empty((b, 5), np.float32), np.empty(b, np.int64), np.empty(b), np.empty(b))
            self._step.act(self.online.arrays(), np.ascontiguousarray(obs, np.float32), np.ascontiguousarray(mask),
                           np.ascontiguousarray(active), u, eps, self.max_q, d.q, d.action, d.max_q, d.significance)
            self._pending_max_q = d.max_q
            return d
        q = self.q_values(obs)
        action = epsilon_greedy(q, mask, eps, u)
        q_own = q[np.arange(len(action)), action].astype(np.float64)
        max_q = np.where(active, np.maximum(self.max_q, q_own), self.max_q)
        self._pending_max_q = max_q
        return Decision(q, action, max_q, transfer.self_significance(q_own, max_q))

    def state_keys(self, obs: np.ndarray) -> list[bytes]:
        """The visit-count keys of this step's observations ``obs`` (made once per step)."""
        if self._keys is None:
            self._keys = VisitCounts.keys(obs)
        return self._keys

    def ask(self, kind: str, obs: np.ndarray, active: np.ndarray, episode: int, step: int) -> np.ndarray:
        """(B,) bool: the learner queries the others this step, by the advice rule ``kind``."""
        return advice_rule(kind).ask(self, obs, active, episode, step)

    def answer(self, kind: str, obs: np.ndarray, mask: np.ndarray, successes: np.ndarray,
               significance: np.ndarray, advisee: np.ndarray, valid: np.ndarray,
               episode: int, step: int, rows: np.ndarray | None = None) -> Answers:
        """Row b (or row ``rows[k]``) answers a query of agent ``advisee[k]`` about ``obs[k]`` where ``valid[k]``,
        by the advice rule ``kind``; the advised action is greedy over the advisee's mask."""
        r = np.arange(len(self.tau)) if rows is None else np.asarray(rows, dtype=np.int64)
        q = self.q_values(obs, rows)
        return advice_rule(kind).answer(self, q, greedy(q, mask), obs, mask, successes, significance, advisee, valid,
                                        r, episode, step)

    def kt_answer_all(self, obs: np.ndarray, mask: np.ndarray, asking: np.ndarray, significance: np.ndarray,
                      n: int) -> Answers | None:
        """With the compiled step, :meth:`answer` by the KT rule of every other row of its seed (rows of seeds of
        ``n`` agents) to every asking row, as (B, n) answers gathered per advisee (column advisor id) in one
        kernel call; None on the other paths (the caller answers pair by pair: the numpy version)."""
        if self._step is None:
            return None
        b = len(asking)
        out = Answers(np.empty((b, n), bool), np.empty((b, n), np.int64), np.empty((b, n), np.int64),
                      np.empty((b, n)))
        self._step.kt_answer(self.online.arrays(), np.ascontiguousarray(obs, dtype=np.float32),
                             np.ascontiguousarray(mask, dtype=bool), np.ascontiguousarray(asking, dtype=bool),
                             self.successes, np.ascontiguousarray(significance, dtype=np.float64), self.max_q,
                             self.agents, n, out.gives, out.action, out.successes, out.significance)
        return out

    def adopt(self, kind: str, decision: Decision, obs: np.ndarray, mask: np.ndarray, answers: Answers,
              mutate: bool, episode: int, step: int) -> np.ndarray:
        """The executed action (B,) from the answers gathered per advisee (B, K), K ordered by advisor id."""
        return advice_rule(kind).adopt(self, decision, obs, mask, answers, mutate, episode, step)

    def stage_given(self, rows: np.ndarray, gives: np.ndarray) -> None:
        """Count answers given by ``rows`` this step against the give budget (committed in :meth:`end_step`)."""
        np.add.at(self._pending_given, rows, gives)
        self._given_staged = True

    # --------------------------------------------------------------- after step
    def share(self, q_executed: np.ndarray, acted: np.ndarray, episode: int, own: Transitions | None = None,
              rule: str = "q-trigger") -> np.ndarray:
        """(B,) bool: broadcast this step's experience ``own`` (its executed action's Q ``q_executed``), by the
        sharing rule ``rule`` (default: Eq. 11-13, with tau and Qbar of step t-1)."""
        return sharing_rule(rule).decide(self, q_executed, own, acted, episode)

    def td_errors(self, own: Transitions, q_executed: np.ndarray) -> np.ndarray:
        """(B,) float64 ``y - Q(o, a)`` of each row's transition ``own``, by the target the learner trains on
        (``y = r + gamma max_a' Q_target(o', a')`` over the feasible a', 0 past a terminal or with none feasible),
        with the networks as they are (before this step's update); ``q_executed``: ``Q(o, a)`` of the online net."""
        if self._kernel is not None:
            q_next = np.empty((len(own.action), 5), dtype=np.float32)
            self._kernel.forward(self.target.arrays(), self._all_rows, np.ascontiguousarray(own.next_obs, np.float32),
                                 q_next)
        else:
            q_next = self._torch.q_values(self.target, own.next_obs)
        best = np.where(own.next_mask, q_next, -np.inf).max(1)
        best = np.where(own.next_mask.any(1) & ~own.terminal, best, np.float32(0.0))
        y = own.reward + np.float32(self.cfg.gamma) * best
        return y.astype(np.float64) - q_executed

    def end_step(self, phase: Phase, own: Transitions, acted: np.ndarray, incoming: Sequence[Incoming] | Peers,
                 reached_target: np.ndarray, obs: np.ndarray, episode: int, step: int) -> None:
        """Store own then received experiences, learn, and commit the step's staged state; ``phase`` a
        :class:`~agent_node.methods.Phase` or the :class:`~agent_node.methods.RowPhases` of rows that differ."""
        groups = phase.groups()
        if isinstance(incoming, Peers):
            if self._step is not None and len(groups) == 1 and phase.learning == "replay":  # stores in one call
                c, buf = np.ascontiguousarray, self.buffer
                self._step.store_peers(buf.data, buf.capacity, buf.size, buf.ptr, c(acted, bool),
                                       c(incoming.shared, bool), incoming.n, c(own.obs, np.float32),
                                       c(own.next_obs, np.float32), c(own.action, np.int64), c(own.reward, np.float32),
                                       c(own.next_mask, bool), c(own.terminal, bool), c(incoming.q, np.float64),
                                       self.q_slots)
                self._commit(phase, own, acted, episode, step, obs, reached_target)
                return
            incoming = incoming.incoming(self.agents)
        for ph, rows in groups:
            mine = acted if rows is None else acted & rows
            if ph.learning == "replay":
                self.buffer.add(mine, own)
                for inc in incoming:
                    self.buffer.add(inc.valid if rows is None else inc.valid & rows, inc.transitions)
            elif ph.learning == "window":
                self.window.add(mine, own)
        for inc in incoming:
            rows = np.flatnonzero(inc.valid)
            self.q_slots[rows, inc.sender[rows]] = inc.q[rows]
        self._commit(phase, own, acted, episode, step, obs, reached_target)

    def _commit(self, phase: Phase, own: Transitions, acted: np.ndarray, episode: int, step: int, obs: np.ndarray,
                reached_target: np.ndarray) -> None:
        """:meth:`end_step` after the stores: learn, and commit the step's staged state."""
        groups = phase.groups()
        for ph, rows in groups:
            self._learn(ph, own, acted if rows is None else acted & rows, episode, step)
        self.successes += reached_target
        self.max_q = self._pending_max_q
        if self._given_staged:  # (the budget is never below 0: unchanged when nothing was given)
            self.give_budget = np.maximum(self.give_budget - self._pending_given, 0)
            self._pending_given = np.zeros_like(self._pending_given)
            self._given_staged = False
        for ph, rows in groups:
            if ph.advice is not None and advice_rule(ph.advice).counts_visits:
                self.visits.add(acted if rows is None else acted & rows, self.state_keys(obs))

    def _learn(self, phase: Phase, own: Transitions, acted: np.ndarray, episode: int, step: int) -> None:
        """One SGD step for every learner that acted: a minibatch of the replay buffer (or of the Boosting window),
        or its latest transition (Eq. 21), at the phase's learning rate.

        Each network's numbers depend only on its own slice, so the learners that do not learn this
        step are either left out of the batch (when they are many) or carried with a zero step.
        """
        cfg = self.cfg
        store = self.buffer if phase.learning == "replay" else self.window if phase.learning == "window" else None
        replay = store is not None
        lr = cfg.lr if phase.lr is None else phase.lr
        if replay and self._step is not None:  # rows, minibatch indices and updates in one call
            self._step.learn(self.online.arrays(), self.target.arrays(), store.data, store.capacity, store.size,
                             np.ascontiguousarray(acted), self.draw(Purpose.REPLAY, episode, step, cfg.batch_size),
                             self.tau, np.full(len(acted), lr, np.float32), cfg.gamma, cfg.target_sync)
            return
        if not replay and self._step is not None:  # the rows, their transitions and updates in one call
            c = np.ascontiguousarray
            self._step.learn_online(self.online.arrays(), self.target.arrays(), c(own.obs, np.float32),
                                    c(own.next_obs, np.float32), c(own.action, np.int64), c(own.reward, np.float32),
                                    c(own.next_mask, bool), c(own.terminal, bool), c(acted, bool), self.tau, lr,
                                    cfg.gamma, cfg.target_sync)
            return
        learning = acted & (store.size >= cfg.batch_size) if replay else acted
        rows = learning.nonzero()[0]
        if rows.size == 0:
            return
        if self._kernel is not None:
            self._learn_compiled(store, own, rows, lr, episode, step)
        else:
            self._learn_torch(store, own, rows, learning, lr, episode, step)

    def _learn_torch(self, store: ReplayBuffer | None, own: Transitions, rows: np.ndarray, learning: np.ndarray,
                     lr: float, episode: int, step: int) -> None:
        """:meth:`_learn` on the torch path, for ``rows`` (the learning rows, int64; ``learning`` their (B,) mask)."""
        cfg, tp = self.cfg, self._torch
        compact = 2 * rows.size <= len(learning)
        batch_rows = rows if compact else self._all_rows
        if store is not None:
            u = self.draw(Purpose.REPLAY, episode, step, cfg.batch_size)
            packed = store.gather(batch_rows, u[rows] if compact else u)
        else:
            packed = own.take(batch_rows).pack()[:, None]
        batch = tp.Minibatch.unpack(packed, self.buffer.obs_dim)
        if compact:
            online, target = tp.select(self.online, rows), tp.select(self.target, rows)
        else:
            online, target = self.online, self.target
        q_next = np.where(batch.next_mask, tp.forward(target, batch.next_obs).numpy(), -np.inf).max(2)
        q_next = np.where(batch.next_mask.any(2) & ~batch.terminal, q_next, np.float32(0.0))
        y = batch.reward + cfg.gamma * q_next
        every = rows.size == len(learning)
        tp.sgd_step(online, batch.obs, batch.action, y, lr, None if compact or every else learning)
        if compact:
            tp.put(self.online, rows, online)
        self.tau[rows] += 1
        sync = rows[self.tau[rows] % cfg.target_sync == 0]
        if sync.size:
            tp.put(self.target, sync, tp.select(self.online, sync))

    def _learn_compiled(self, store: ReplayBuffer | None, own: Transitions, rows: np.ndarray, lr: float, episode: int,
                        step: int) -> None:
        """:meth:`_learn` for ``rows`` (learning rows, int64) in one call of the kernel's update (the same bits): a
        minibatch of ``store`` (the replay buffer or the Boosting window), or the latest transition without one
        (with the compiled step the kernel's ``learn`` and ``learn_online`` do this part too)."""
        cfg = self.cfg
        if store is not None:
            data = store.data
            index = store.index(rows, self.draw(Purpose.REPLAY, episode, step, cfg.batch_size)[rows])
        else:
            data = own.take(rows).pack()
            index = np.arange(rows.size, dtype=np.int64)[:, None]
        self.tau[rows] += 1
        sync = self.tau[rows] % cfg.target_sync == 0
        self._kernel.update(self.online.arrays(), self.target.arrays(), data, index, rows,
                            np.full(rows.size, lr, dtype=np.float32), cfg.gamma, sync)


def _same_shape(mine: np.ndarray, state: dict[str, np.ndarray], key: str) -> np.ndarray:
    """``state[key]`` as an array, ValueError unless it has the shape of ``mine`` (a learner of another config)."""
    saved = np.asarray(state[key])
    if saved.shape != mine.shape:
        raise ValueError(f"{key} has shape {saved.shape}, this learner's is {mine.shape}")
    return saved
