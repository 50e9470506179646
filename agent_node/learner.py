"""The I-DQN learner every method shares (docs/spec.md section 2), batched over learners.

Row b of every array is one learner, keyed by ``(seeds[b], agents[b])``. The sweep engine
holds all (seed, agent) learners in one instance; an agent node holds one row. A step
calls, in this order: :meth:`decide`; for advice, :meth:`ask` (advisee), :meth:`answer`
(advisors, once per query) and :meth:`adopt` (advisee); after the environment step,
:meth:`share`; then :meth:`end_step` with the step's own and received experiences.

Step timing (docs/spec.md section 4): every decision and answer in step t uses the state as it
stood at the end of step t-1. State that step t changes (``M``, visit counts, the give
budget, counters, networks) is staged and committed in :meth:`end_step`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent_node import kernel, transfer
from agent_node.config import LearnerConfig, check_together
from agent_node.methods import Phase
from agent_node.policy import epsilon_greedy, greedy
from agent_node.qnet import QNet, init_qnet
from agent_node.replay import ReplayBuffer, Transitions
from protocol.keyed_random import Purpose, uniforms


@dataclass
class Decision:
    """A learner's own choice in one step, before any advice."""

    q: np.ndarray  # (B, 5) float32: Q(o, .) of the online network
    action: np.ndarray  # (B,) int64: epsilon-greedy over feasible actions
    max_q: np.ndarray  # (B,) float64: M after this choice (committed at the end of the step)
    significance: np.ndarray  # (B,) float64: h = Q(o, a_own) / M


@dataclass
class Answers:
    """Advisors' answers to one query each: (B,) arrays, or (B, K) when gathered per advisee."""

    gives: np.ndarray  # bool: an answer is sent
    action: np.ndarray  # int64: the advised action (greedy over the advisee's mask)
    successes: np.ndarray  # int64: l_j (KT rules)
    significance: np.ndarray  # float64: h_j (KT rules)


@dataclass
class Incoming:
    """Experiences received from one sender per receiving row, in sender-id order."""

    sender: np.ndarray  # (B,) int64 agent id of the sender
    valid: np.ndarray  # (B,) bool: row b received one from this sender
    transitions: Transitions
    q: np.ndarray  # (B,) float64: the Q the sender attached (Eq. 12 slot)


class VisitCounts:
    """n(s) per learner for the AdHoc rules; MNT observations are discrete, so the bytes are the key."""

    def __init__(self, batch: int) -> None:
        self._counts: list[dict[bytes, int]] = [{} for _ in range(batch)]

    @staticmethod
    def keys(obs: np.ndarray) -> list[bytes]:
        """One key per row of ``obs`` (B, D)."""
        return [row.tobytes() for row in np.ascontiguousarray(obs, dtype=np.float32)]

    def get(self, keys: Sequence[bytes], rows: np.ndarray | None = None) -> np.ndarray:
        """n(s) of row b (or of row ``rows[k]``) for state ``keys[b]`` (``keys[k]``)."""
        counts = self._counts if rows is None else [self._counts[r] for r in rows]
        return np.array([c.get(k, 0) for c, k in zip(counts, keys)], dtype=np.int64)

    def add(self, rows: np.ndarray, keys: Sequence[bytes]) -> None:
        """Count one visit of ``keys[b]`` for every row b in ``rows``."""
        for b in np.flatnonzero(rows):
            counts = self._counts[b]
            counts[keys[b]] = counts.get(keys[b], 0) + 1

    def to_arrays(self, obs_dim: int) -> dict[str, np.ndarray]:
        """Plain arrays (row, observation, count) for a checkpoint."""
        rows = [b for b, c in enumerate(self._counts) for _ in c]
        obs = [np.frombuffer(k, dtype=np.float32) for c in self._counts for k in c]
        return {
            "visit_rows": np.array(rows, dtype=np.int64),
            "visit_obs": np.stack(obs) if obs else np.zeros((0, obs_dim), np.float32),
            "visit_counts": np.array([v for c in self._counts for v in c.values()], dtype=np.int64),
        }

    def load_arrays(self, rows: np.ndarray, obs: np.ndarray, counts: np.ndarray) -> None:
        """Restore what :meth:`to_arrays` wrote."""
        for c in self._counts:
            c.clear()
        for b, key, n in zip(rows.tolist(), self.keys(obs), counts.tolist()):
            self._counts[b][key] = n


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
        self.buffer = ReplayBuffer(b, cfg.buffer_size, obs_dim)
        #: The Boosting window (--boost-learning window): own transitions from the switch episode on.
        self.window = ReplayBuffer(b, transfer_cfg.boost_window, obs_dim) if transfer_cfg.boost_learning == "window" \
            else None
        self._all_rows = np.arange(b, dtype=np.int64)
        self._kernel = kernel.for_shape(cfg.hidden, cfg.batch_size, obs_dim)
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
        self._advised: list[set[bytes]] = [set() for _ in range(b)]
        self._pending_max_q = self.max_q.copy()
        self._pending_given = np.zeros(b, dtype=np.int64)
        self._keys: list[bytes] | None = None
        self._draws: dict[int, object] = {}  # purpose -> (B, T, count) draws of episode self._draws[-1]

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
        state |= {name: getattr(self, name) for name in self._ARRAYS}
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
        for s in self._advised:
            s.clear()
        self._draws.clear()

    def _draw(self, purpose: Purpose, episode: int, step: int, count: int) -> np.ndarray:
        """(B, count) keyed uniforms at (seed, agent, episode, step, purpose).

        The whole episode's draws of a purpose are made at its first use (the same numbers, one call).
        """
        if step >= self.steps_per_episode:
            return uniforms(self.seeds, self.agents, episode, step, purpose, count)
        table = self._draws.get(purpose)
        if table is None or table.shape[-1] != count or self._draws.get(-1) != episode:
            if self._draws.get(-1) != episode:
                self._draws = {-1: episode}
            steps = np.arange(self.steps_per_episode)[None, :]
            table = uniforms(self.seeds[:, None], self.agents[:, None], episode, steps, purpose, count)
            self._draws[purpose] = table
        return table[:, step]

    def decide(self, obs: np.ndarray, mask: np.ndarray, active: np.ndarray, episode: int, step: int,
               eps: float) -> Decision:
        """Own epsilon-greedy choice; stages ``M = max(M, Q(o, a_own))`` and ``h = Q(o, a_own) / M``."""
        q = self.q_values(obs)
        u = self._draw(Purpose.EXPLORE, episode, step, 2)
        action = epsilon_greedy(q, mask, eps, u)
        q_own = q[np.arange(len(action)), action].astype(np.float64)
        max_q = np.where(active, np.maximum(self.max_q, q_own), self.max_q)
        self._pending_max_q = max_q
        self._keys = None
        return Decision(q, action, max_q, transfer.self_significance(q_own, max_q))

    def _state_keys(self, obs: np.ndarray) -> list[bytes]:
        if self._keys is None:
            self._keys = VisitCounts.keys(obs)
        return self._keys

    def ask(self, kind: str, obs: np.ndarray, active: np.ndarray, episode: int, step: int) -> np.ndarray:
        """(B,) bool: the learner queries the others this step."""
        if kind == "kt":  # --ask-prob, a keyed draw per acting agent and step (default 1: always)
            p = self.transfer_cfg.ask_prob
            if p >= 1.0:
                return active.copy()
            return active & (self._draw(Purpose.ASK, episode, step, 1)[:, 0] < p)
        keys = self._state_keys(obs)
        fresh = np.array([k not in adv for k, adv in zip(keys, self._advised)], dtype=bool)
        p = transfer.adhoc_ask_probability(self.visits.get(keys), self.transfer_cfg.adhoc_v_ask)
        u = self._draw(Purpose.ASK, episode, step, 1)[:, 0]
        return active & fresh & (self.ask_budget > 0) & (u < p)

    def answer(self, kind: str, obs: np.ndarray, mask: np.ndarray, successes: np.ndarray,
               significance: np.ndarray, advisee: np.ndarray, valid: np.ndarray,
               episode: int, step: int, rows: np.ndarray | None = None) -> Answers:
        """Row b (or row ``rows[k]``) answers a query of agent ``advisee[k]`` about ``obs[k]`` where ``valid[k]``.

        KT rules (Eq. 14, checked at the advisor): answer when ``l_i < l_j`` and ``h_i < h_j``.
        AdHoc rules: answer with probability P_give while the give budget lasts.
        """
        r = np.arange(len(self.tau)) if rows is None else np.asarray(rows, dtype=np.int64)
        q = self.q_values(obs, rows)
        action = greedy(q, mask)
        if kind == "kt":
            q_a = q[np.arange(len(action)), action].astype(np.float64)
            h_j = transfer.advisor_significance(q_a, self.max_q[r])
            gives = valid & transfer.advice_qualifies(successes, significance, self.successes[r], h_j)
            return Answers(gives, action, self.successes[r], h_j)
        visits = self.visits.get(VisitCounts.keys(obs), r)
        tc = self.transfer_cfg
        if kind == "adhoc-visit":
            p = transfer.adhoc_visit_give_probability(visits, tc.adhoc_v_give_visit)
        elif kind == "adhoc-td":
            p = transfer.adhoc_td_give_probability(visits, q, mask, tc.adhoc_v_give_td)
        else:
            raise ValueError(f"unknown advice kind {kind!r}")
        u = self._draw(Purpose.GIVE, episode, step, self.n_agents)[r, np.asarray(advisee, dtype=np.int64)]
        gives = valid & (self.give_budget[r] > 0) & (u < p)
        np.add.at(self._pending_given, r, gives)
        zeros = np.zeros(len(action))
        return Answers(gives, action, zeros.astype(np.int64), zeros)

    def adopt(self, kind: str, decision: Decision, obs: np.ndarray, mask: np.ndarray, answers: Answers,
              mutate: bool, episode: int, step: int) -> np.ndarray:
        """The executed action (B,) from the answers gathered per advisee (B, K), K ordered by advisor id."""
        if kind == "kt":
            best = transfer.rank_advice(answers.gives, answers.successes, answers.significance)
        else:
            best_action = transfer.majority_vote(answers.action, answers.gives)
            adopted = best_action >= 0
            self.ask_budget -= adopted
            keys = self._state_keys(obs)
            for b in np.flatnonzero(adopted):
                self._advised[b].add(keys[b])
            return np.where(adopted, best_action, decision.action)
        adopted = best >= 0
        advised = np.take_along_axis(answers.action, np.maximum(best, 0)[:, None], axis=1)[:, 0]
        executed = np.where(adopted, advised, decision.action)
        if mutate:
            u = self._draw(Purpose.MUTATION, episode, step, 2)
            executed = transfer.mutate_advice(executed, adopted, mask, u, self.transfer_cfg.etl_mutation)
        return executed

    # --------------------------------------------------------------- after step
    def share(self, q_executed: np.ndarray, acted: np.ndarray, episode: int) -> np.ndarray:
        """(B,) bool: broadcast this step's experience (Eq. 11-13), with tau and Qbar of step t-1.

        tau (--tau-unit) counts the learner's updates, or the episodes before this one.
        """
        tau = self.tau if self.transfer_cfg.tau_unit == "updates" else np.full(len(self.tau), episode, np.int64)
        return acted & transfer.share_trigger(q_executed, tau, self.q_slots, self.transfer_cfg)

    def end_step(self, phase: Phase, own: Transitions, acted: np.ndarray, incoming: Sequence[Incoming],
                 reached_target: np.ndarray, obs: np.ndarray, episode: int, step: int) -> None:
        """Store own then received experiences, learn, and commit the step's staged state."""
        if phase.learning == "replay":
            self.buffer.add(acted, own)
            for inc in incoming:
                self.buffer.add(inc.valid, inc.transitions)
        elif phase.learning == "window":
            self.window.add(acted, own)
        for inc in incoming:
            rows = np.flatnonzero(inc.valid)
            self.q_slots[rows, inc.sender[rows]] = inc.q[rows]
        self._learn(phase, own, acted, episode, step)
        self.successes += reached_target
        self.max_q = self._pending_max_q
        self.give_budget = np.maximum(self.give_budget - self._pending_given, 0)
        self._pending_given = np.zeros_like(self._pending_given)
        if phase.advice in ("adhoc-td", "adhoc-visit"):
            self.visits.add(acted, self._state_keys(obs))

    def _learn(self, phase: Phase, own: Transitions, acted: np.ndarray, episode: int, step: int) -> None:
        """One SGD step for every learner that acted: a minibatch of the replay buffer (or of the Boosting window),
        or its latest transition (Eq. 21), at the phase's learning rate.

        Each network's numbers depend only on its own slice, so the learners that do not learn this
        step are either left out of the batch (when they are many) or carried with a zero step.
        """
        cfg = self.cfg
        store = self.buffer if phase.learning == "replay" else self.window if phase.learning == "window" else None
        replay = store is not None
        learning = acted & (store.size >= cfg.batch_size) if replay else acted
        rows = learning.nonzero()[0]
        if rows.size == 0:
            return
        lr = cfg.lr if phase.lr is None else phase.lr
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
            u = self._draw(Purpose.REPLAY, episode, step, cfg.batch_size)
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
        """:meth:`_learn` for ``rows`` (learning rows, int64) in one call of the compiled kernel (the same bits):
        a minibatch of ``store`` (the replay buffer or the Boosting window), or the latest transition without one."""
        cfg = self.cfg
        if store is not None:
            data = store.data
            index = store.index(rows, self._draw(Purpose.REPLAY, episode, step, cfg.batch_size)[rows])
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
