"""The shared batched I-DQN learner and its transfer state (docs/spec.md sections 2-4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agent_node.learner import Answers, BatchedLearner, Incoming, LearnerConfig
from agent_node.methods import Phase
from agent_node.policy import random_feasible
from agent_node.replay import Transitions
from agent_node.transfer import TransferConfig
from protocol.keyed_random import Purpose, uniforms

REPLAY = Phase(share=False, advice=None, learning="replay")
SHARE = Phase(share=True, advice=None, learning="replay")
ONLINE = Phase(share=False, advice="kt", learning="online")
ADHOC_VISIT = Phase(share=False, advice="adhoc-visit", learning="replay")
ADHOC_TD = Phase(share=False, advice="adhoc-td", learning="replay")
D = 3  # observation size of the small learners here
ALL = np.ones(5, dtype=bool)


def make_learner(n_rows=2, n_agents=None, seeds=None, agents=None, transfer_cfg=None, obs_dim=D, **cfg):
    """Rows are agents 0..n_rows-1 of seed 0 unless seeds / agents are given."""
    seeds = np.zeros(n_rows, dtype=np.int64) if seeds is None else np.asarray(seeds)
    agents = np.arange(n_rows) if agents is None else np.asarray(agents)
    n_agents = len(agents) if n_agents is None else n_agents
    base = dict(hidden=4, batch_size=2, buffer_size=8, target_sync=3, gamma=0.5)  # the hand values take gamma 0.5
    base.update(cfg)
    return BatchedLearner(LearnerConfig(**base), transfer_cfg or TransferConfig(), obs_dim, seeds, agents, n_agents)


def logit(q: float) -> float:
    return math.log(q / (1.0 - q))


def const_q(net, row: int, qs) -> None:
    """Make network ``row`` output Q = qs for every observation: all weights 0, output bias logit(qs).

    Then h1 = h2 = sigmoid(0) = 0.5 for any input, and dz2 = dz3 . w3^T = 0, so an SGD step moves
    only the output bias b3[a] and the output weights w3[:, a] of the actions taken.
    """
    for p in (net.w1, net.b1, net.w2, net.b2, net.w3):
        p[row] = 0.0
    net.b3[row, 0] = np.array([logit(q) for q in qs], dtype=np.float32)


def obs_rows(*values) -> np.ndarray:
    return np.array([[v, 1.0 - v, 0.5] for v in values], dtype=np.float32)


def transitions(rewards, actions, terminal, next_mask=None, obs=None) -> Transitions:
    b = len(rewards)
    obs = obs_rows(*np.linspace(0.1, 0.9, b)) if obs is None else obs
    nm = np.tile(ALL, (b, 1)) if next_mask is None else np.asarray(next_mask, dtype=bool)
    return Transitions(obs, np.asarray(actions, dtype=np.int64), np.asarray(rewards, dtype=np.float32),
                       obs[:, ::-1].copy(), nm, np.asarray(terminal, dtype=bool))


def snapshot(net):
    return [p.clone() for p in net.tensors()]


def rows_equal(net, snap, row) -> bool:
    return all(torch.equal(p[row], q[row]) for p, q in zip(net.tensors(), snap))


def end(learner, phase, own, acted, incoming=(), reached=None, obs=None, episode=0, step=0):
    b = len(acted)
    reached = np.zeros(b, dtype=bool) if reached is None else np.asarray(reached)
    learner.end_step(phase, own, np.asarray(acted), list(incoming), reached, own.obs if obs is None else obs,
                     episode, step)


# ------------------------------------------------------------------ decide
def test_decide_stages_M_and_h_and_commits_at_end_step():
    lr = make_learner(2)
    const_q(lr.online, 0, [0.2, 0.4, 0.6, 0.8, 0.3])
    const_q(lr.online, 1, [0.5, 0.5, 0.5, 0.5, 0.5])
    obs = obs_rows(0.1, 0.2)
    mask = np.tile(ALL, (2, 1))
    active = np.array([True, False])
    d = lr.decide(obs, mask, active, episode=0, step=0, eps=0.0)
    assert d.action.tolist()[0] == 3  # greedy: Q = 0.8
    # M = max(0, 0.8) = 0.8, h = 0.8 / 0.8 = 1; the inactive row keeps M = 0
    assert d.max_q.tolist() == [pytest.approx(0.8), 0.0]
    assert d.significance[0] == pytest.approx(1.0)
    assert lr.max_q.tolist() == [0.0, 0.0]  # staged, not yet committed
    end(lr, REPLAY, transitions([0, 0], [3, 0], [False, False]), active)
    assert lr.max_q.tolist() == [pytest.approx(0.8), 0.0]
    # next step, only actions 0, 1 feasible: greedy 1 (Q = 0.4); M stays 0.8; h = 0.4 / 0.8 = 0.5
    mask2 = np.array([[True, True, False, False, False], ALL])
    d = lr.decide(obs, mask2, active, 0, 1, 0.0)
    assert d.action[0] == 1
    assert d.max_q[0] == pytest.approx(0.8)
    assert d.significance[0] == pytest.approx(0.5)


def test_decide_explores_with_keyed_draws():
    lr = make_learner(3)
    obs = obs_rows(0.1, 0.2, 0.3)
    mask = np.array([[True, False, True, False, True], [False, True, True, False, False], ALL])
    d = lr.decide(obs, mask, np.ones(3, bool), episode=4, step=7, eps=1.0)
    u = uniforms(np.zeros(3, dtype=np.int64), np.arange(3), 4, 7, Purpose.EXPLORE, 2)
    assert d.action.tolist() == random_feasible(mask, u[:, 1]).tolist()
    assert all(mask[b, d.action[b]] for b in range(3))


# ---------------------------------------------------------- experience sharing
def test_share_uses_tau_and_slots_of_previous_step_and_slots_fill_from_incoming():
    lr = make_learner(3)
    acted = np.array([True, False, True])
    # tau = 0, no slot heard: f = Q * 149.4 > 0 -> every acting learner shares
    assert lr.share(np.array([0.1, 0.1, 0.1]), acted, 0).tolist() == [True, False, True]
    own = transitions([0.1, 0.2, 0.3], [0, 1, 2], [False] * 3)
    incoming = [
        Incoming(np.full(3, 1), np.array([True, False, True]), own, np.array([0.9, 0.9, 0.9])),
        Incoming(np.full(3, 2), np.array([True, False, False]), own, np.array([0.3, 0.3, 0.3])),
    ]
    end(lr, SHARE, own, acted, incoming)
    # row 0 heard 1 (0.9) and 2 (0.3); row 2 heard 1 (0.9) -- never from itself
    np.testing.assert_array_equal(lr.q_slots, [[0.0, 0.9, 0.3], [0.0, 0.0, 0.0], [0.0, 0.9, 0.0]])
    lr.tau[:] = 5000  # f = 2Q
    # row 0: Qbar = (0.9 + 0.3) / 2 = 0.6, f = 2 * 0.3 = 0.6 -> not > (strict)
    # row 1: Qbar = 0, f = 0.6 -> share;  row 2: Qbar = 0.9 / 2 = 0.45, f = 2 * 0.23 = 0.46 -> share
    got = lr.share(np.array([0.3, 0.3, 0.23]), np.ones(3, bool), 0)
    assert got.tolist() == [False, True, True]
    # a learner that did not act never shares
    assert lr.share(np.array([0.3, 0.3, 0.23]), np.zeros(3, bool), 0).tolist() == [False, False, False]


def test_slots_are_latest_broadcast_and_never_reset():
    lr = make_learner(2)
    own = transitions([0.0, 0.0], [0, 0], [False, False])
    end(lr, SHARE, own, np.array([True, True]), [Incoming(np.full(2, 1), np.array([True, False]), own, np.full(2, 0.7))])
    end(lr, SHARE, own, np.array([True, True]), [Incoming(np.full(2, 1), np.array([True, False]), own, np.full(2, 0.2))])
    end(lr, SHARE, own, np.array([True, True]), [Incoming(np.full(2, 1), np.array([False, False]), own, np.full(2, 0.9))])
    lr.start_episode()
    assert lr.q_slots[0].tolist() == [0.0, pytest.approx(0.2)]


# ------------------------------------------------------------ replay storage
def reward_col(lr, row, i):
    return lr.buffer.data[row * lr.buffer.capacity + i, 2 * D + 1].item()


def test_buffer_own_then_received_in_sender_order_done_receiver_stores():
    lr = make_learner(2, n_agents=3, batch_size=4)
    before = snapshot(lr.online)
    own = transitions([0.10, 0.20], [0, 1], [False, False])
    s0 = transitions([0.30, 0.31], [0, 0], [False, False])
    s1 = transitions([0.40, 0.41], [0, 0], [False, False])
    s2 = transitions([0.50, 0.51], [0, 0], [True, True])
    incoming = [
        Incoming(np.full(2, 0), np.array([False, True]), s0, np.full(2, 0.1)),
        Incoming(np.full(2, 1), np.array([True, False]), s1, np.full(2, 0.1)),
        Incoming(np.full(2, 2), np.array([True, True]), s2, np.full(2, 0.1)),
    ]
    # row 0 acted; row 1 is done for the episode but still receives
    end(lr, REPLAY, own, np.array([True, False]), incoming)
    assert lr.buffer.size.tolist() == [3, 2]
    assert [reward_col(lr, 0, i) for i in range(3)] == pytest.approx([0.10, 0.40, 0.50])
    assert [reward_col(lr, 1, i) for i in range(2)] == pytest.approx([0.31, 0.51])
    # fields are stored as sent
    d = lr.buffer.data[0]
    np.testing.assert_array_equal(d[:D], own.obs[0])
    np.testing.assert_array_equal(d[D : 2 * D], own.next_obs[0])
    assert d[2 * D] == 0 and d[2 * D + 7] == 0.0
    assert lr.buffer.data[2, 2 * D + 7].item() == 1.0  # s2 terminal
    # no update until the buffer holds batch_size (4)
    assert lr.tau.tolist() == [0, 0]
    assert all(rows_equal(lr.online, before, r) for r in range(2))
    # next step: row 0 acts (size 4 -> learns); row 1 acts with size 3 -> no update
    end(lr, REPLAY, own, np.array([True, True]), step=1)
    assert lr.buffer.size.tolist() == [4, 3]
    assert lr.tau.tolist() == [1, 0]
    assert not rows_equal(lr.online, before, 0)
    assert rows_equal(lr.online, before, 1)


def test_buffer_is_fifo_ring():
    lr = make_learner(1, buffer_size=3, batch_size=10)
    for k in range(5):
        end(lr, REPLAY, transitions([0.1 * (k + 1)], [0], [False]), np.array([True]), step=k)
    # capacity 3 after 5 writes: slots hold writes 4, 5, 3 (slot = write index mod 3)
    assert lr.buffer.size.tolist() == [3]
    assert [reward_col(lr, 0, i) for i in range(3)] == pytest.approx([0.4, 0.5, 0.3])


# ------------------------------------------------------------------ targets
TARGET_Q = [0.2, 0.9, 0.75, 0.1, 0.6]
NEXT_MASK = [True, False, True, False, False]  # feasible next actions {0, 2}: max target Q = 0.75


def prepared(phase_rows=1, **cfg):
    """Online networks output 0.5 everywhere, targets output TARGET_Q."""
    lr = make_learner(phase_rows, **cfg)
    for r in range(phase_rows):
        const_q(lr.online, r, [0.5] * 5)
        const_q(lr.target, r, TARGET_Q)
    return lr


def check_update(lr, row, action, db3):
    # only b3[a] and w3[:, a] move: w3[j, a] changes by h2_j * db3 = 0.5 * db3
    b3 = lr.online.b3[row, 0].tolist()
    w3 = lr.online.w3[row]
    assert b3[action] == pytest.approx(db3, abs=2e-7)
    assert [b3[c] for c in range(5) if c != action] == [0.0] * 4
    np.testing.assert_allclose(w3[:, action], 0.5 * db3, atol=2e-7)
    assert np.all(np.delete(w3, action, axis=1) == 0.0)
    for p in (lr.online.w1, lr.online.b1, lr.online.w2, lr.online.b2):
        assert np.all(p[row] == 0.0)


@pytest.mark.parametrize("phase", [REPLAY, ONLINE], ids=["replay", "online"])
def test_terminal_target_is_reward(phase):
    # y = r = 0.25; q_a = 0.5; err = -0.25; dz3 = -2 * err * q (1 - q) / K = 0.5 * 0.25 = 0.125
    # b3[2] = 0 - 0.5 * 0.125 = -0.0625; w3[:, 2] = -0.5 * 0.5 * 0.125 = -0.03125
    lr = prepared(1, batch_size=1)
    own = transitions([0.25], [2], [True], next_mask=[NEXT_MASK])
    end(lr, phase, own, np.array([True]))
    assert lr.tau.tolist() == [1]
    check_update(lr, 0, 2, -0.0625)
    assert lr.online.b3[0, 0, 2].item() == -0.0625 and lr.online.w3[0, 0, 2].item() == -0.03125


@pytest.mark.parametrize("phase", [REPLAY, ONLINE], ids=["replay", "online"])
def test_timeout_bootstraps_from_target_over_next_feasible_actions(phase):
    # y = r + gamma * max_{a' in {0, 2}} Q_target(o', a') = 0.25 + 0.5 * 0.75 = 0.625
    # err = 0.625 - 0.5 = 0.125; dz3 = -2 * 0.125 * 0.25 = -0.0625; b3[3] = +0.5 * 0.0625 = 0.03125
    # (online net instead of target: y = 0.5, no change; max over all five: y = 0.7, b3 = 0.05;
    #  time-out treated as terminal: y = 0.25, b3 = -0.0625)
    lr = prepared(1, batch_size=1)
    own = transitions([0.25], [3], [False], next_mask=[NEXT_MASK])
    end(lr, phase, own, np.array([True]))
    check_update(lr, 0, 3, 0.03125)


def test_replay_batch_mean_over_identical_samples():
    # batch 2 drawn from two stored copies of one transition: the mean equals the single-sample step
    lr = prepared(1, batch_size=2, n_agents=2)
    own = transitions([0.25], [3], [False], next_mask=[NEXT_MASK])
    end(lr, REPLAY, own, np.array([True]), [Incoming(np.full(1, 1), np.array([True]), own, np.zeros(1))])
    assert lr.buffer.size.tolist() == [2]
    check_update(lr, 0, 3, 0.03125)


# ------------------------------------------------------------ online learning
def test_online_learning_neither_writes_nor_samples_the_buffer():
    lr = prepared(2, batch_size=2)
    # fill the buffers in a replay phase with transitions that would pull Q the other way
    # (reward 0, terminal), but keep the networks: these rows did not act
    filler = transitions([0.0, 0.0], [3, 3], [True, True])
    end(lr, REPLAY, filler, np.array([False, False]), [Incoming(np.full(2, 1), np.ones(2, bool), filler, np.zeros(2))])
    end(lr, REPLAY, filler, np.array([False, False]), [Incoming(np.full(2, 1), np.ones(2, bool), filler, np.zeros(2))])
    assert lr.buffer.size.tolist() == [2, 2]
    before_data = lr.buffer.data.copy()
    target_before = snapshot(lr.target)
    online_before = snapshot(lr.online)
    own = transitions([0.25, 0.25], [3, 3], [False, False], next_mask=[NEXT_MASK, NEXT_MASK])
    incoming = [Incoming(np.full(2, 1), np.ones(2, bool), filler, np.zeros(2))]
    # row 0 acts, row 1 is done
    end(lr, ONLINE, own, np.array([True, False]), incoming)
    assert lr.buffer.size.tolist() == [2, 2]
    assert np.array_equal(lr.buffer.data, before_data)
    check_update(lr, 0, 3, 0.03125)  # from its own latest transition only, batch 1
    assert rows_equal(lr.online, online_before, 1)
    assert lr.tau.tolist() == [1, 0]
    # target network kept (not replaced by the online one)
    assert all(torch.equal(p, q) for p, q in zip(lr.target.tensors(), target_before))


@pytest.mark.parametrize("phase", [REPLAY, ONLINE], ids=["replay", "online"])
def test_tau_counts_updates_and_target_syncs_every_target_sync_steps(phase):
    lr = make_learner(2, batch_size=1, target_sync=3)
    target0 = snapshot(lr.target)
    own = transitions([0.3, 0.6], [1, 4], [False, False])
    taus = []
    for step in range(7):
        acted = np.array([True, step % 2 == 0])  # row 1 acts on steps 0, 2, 4, 6
        end(lr, phase, own, acted, step=step)
        taus.append(lr.tau.tolist())
        if step == 1:  # row 0: tau 2 -- target unchanged; row 1: tau 1
            assert rows_equal(lr.target, target0, 0) and rows_equal(lr.target, target0, 1)
        if step == 2:  # row 0: tau 3 -> synced to online; row 1: tau 2 -> unchanged
            assert all(torch.equal(p[0], q[0]) for p, q in zip(lr.target.tensors(), lr.online.tensors()))
            assert rows_equal(lr.target, target0, 1)
            synced0 = snapshot(lr.target)
        if step in (3, 4):  # row 0 tau 4, 5: target stays at the tau = 3 copy
            assert rows_equal(lr.target, synced0, 0)
        if step == 4:  # row 1: tau 3 -> synced
            assert all(torch.equal(p[1], q[1]) for p, q in zip(lr.target.tensors(), lr.online.tensors()))
    assert taus == [[1, 1], [2, 1], [3, 2], [4, 2], [5, 3], [6, 3], [7, 4]]


@pytest.mark.parametrize("phase", [REPLAY, ONLINE], ids=["replay", "online"])
@pytest.mark.parametrize("learning", [[True, False, False, False], [True, True, True, False]],
                         ids=["few-learn", "most-learn"])
def test_rows_that_do_not_act_stay_bit_identical(phase, learning):
    lr = make_learner(4, batch_size=1)
    on0, ta0 = snapshot(lr.online), snapshot(lr.target)
    own = transitions([0.3, 0.6, 0.9, 0.1], [1, 4, 0, 2], [False, False, True, False])
    acted = np.array(learning)
    for step in range(4):
        end(lr, phase, own, acted, step=step)
    for r in range(4):
        if acted[r]:
            assert not rows_equal(lr.online, on0, r)
        else:
            assert rows_equal(lr.online, on0, r) and rows_equal(lr.target, ta0, r)
    assert lr.tau.tolist() == [4 * a for a in learning]


# --------------------------------------------------------------- KT advising
def test_kt_ask_is_every_active_learner():
    lr = make_learner(3)
    active = np.array([True, False, True])
    assert lr.ask("kt", obs_rows(0.1, 0.2, 0.3), active, 0, 0).tolist() == [True, False, True]


def test_kt_answer_greedy_over_advisee_mask_and_eq14_at_advisor():
    lr = make_learner(3)
    const_q(lr.online, 1, [0.9, 0.6, 0.4, 0.95, 0.1])
    const_q(lr.online, 2, [0.3, 0.2, 0.7, 0.99, 0.1])
    lr.successes[:] = [0, 2, 1]
    lr.max_q[:] = [0.5, 0.8, 0.4]
    adv_mask = np.tile([False, True, True, False, False], (3, 1))  # the advisee's mask
    obs = np.tile(obs_rows(0.3), (3, 1))
    # advisee 0 asks with l_i = 0, h_i = 0.8
    ans = lr.answer("kt", obs, adv_mask, np.zeros(3, np.int64), np.full(3, 0.8), np.zeros(3, np.int64),
                    np.array([False, True, True]), 0, 0)
    # advisor 1: greedy over {1, 2} -> 1 (0.6, not the masked 0.95); h = 0.6 / max(0.8, 0.6) = 0.75
    #   l 0 < 2 but h 0.8 < 0.75 fails -> no reply
    # advisor 2: greedy over {1, 2} -> 2 (0.7); h = 0.7 / max(0.4, 0.7) = 1; 0 < 1 and 0.8 < 1 -> reply
    assert ans.action[1:].tolist() == [1, 2]
    assert ans.significance[1:].tolist() == [pytest.approx(0.75), pytest.approx(1.0)]
    assert ans.successes.tolist() == [0, 2, 1]
    assert ans.gives.tolist() == [False, False, True]
    # answering does not touch M_j
    assert lr.max_q.tolist() == [0.5, 0.8, 0.4]


def test_successes_committed_at_end_step():
    lr = make_learner(2)
    lr.decide(obs_rows(0.1, 0.2), np.tile(ALL, (2, 1)), np.ones(2, bool), 0, 0, 0.0)
    own = transitions([1.0, 0.1], [0, 0], [True, False])
    ans_before = lr.answer("kt", obs_rows(0.1, 0.2), np.tile(ALL, (2, 1)), np.zeros(2, np.int64), np.zeros(2),
                           np.array([1, 0]), np.ones(2, bool), 0, 0)
    assert ans_before.successes.tolist() == [0, 0]  # l of the end of the previous step
    assert ans_before.gives.tolist() == [False, False]  # l_i = 0 < l_j = 0 fails
    end(lr, REPLAY, own, np.ones(2, bool), reached=np.array([True, False]))
    assert lr.successes.tolist() == [1, 0]


def kt_answers(gives, actions, successes, significance):
    return Answers(np.array(gives, bool), np.array(actions, np.int64), np.array(successes, np.int64),
                   np.array(significance, np.float64))


def test_kt_adopt_eq15_ties_lowest_and_no_reply_keeps_own():
    lr = make_learner(3)
    d = lr.decide(obs_rows(0.1, 0.2, 0.3), np.tile(ALL, (3, 1)), np.ones(3, bool), 0, 0, 0.0)
    own = d.action.copy()
    answers = kt_answers(
        gives=[[False, True, True], [True, False, True], [False, False, False]],
        actions=[[0, 4, 1], [3, 0, 2], [1, 1, 1]],
        successes=[[0, 2, 4], [3, 0, 3], [0, 0, 0]],
        significance=[[0.0, 0.9, 0.5], [0.5, 0.0, 0.5], [0.0, 0.0, 0.0]],
    )
    # row 0: l*h = 1.8 (advisor 1) vs 2.0 (advisor 2) -> advisor 2's action 1
    # row 1: 1.5 vs 1.5 -> tie -> advisor 0's action 3;  row 2: no reply -> own action
    got = lr.adopt("kt", d, obs_rows(0.1, 0.2, 0.3), np.tile(ALL, (3, 1)), answers, False, 0, 0)
    assert got.tolist() == [1, 3, own[2]]


def test_etl_mutation_only_on_adopted_advice_with_keyed_draw():
    lr = make_learner(2)
    mask = np.array([[True, False, True, False, True], [True, False, True, False, True]])
    obs = obs_rows(0.1, 0.2)
    mutated = kept = 0
    for step in range(300):
        d = lr.decide(obs, mask, np.ones(2, bool), 3, step, 0.0)
        # row 0 gets advice (action 2) from advisor 1; row 1 gets none
        answers = kt_answers([[False, True], [False, False]], [[0, 2], [0, 0]], [[0, 1], [0, 0]],
                             [[0.0, 0.9], [0.0, 0.0]])
        got = lr.adopt("kt", d, obs, mask, answers, True, 3, step)
        u = uniforms(np.zeros(2, np.int64), np.arange(2), 3, step, Purpose.MUTATION, 2)
        if u[0, 0] < 0.1:
            assert got[0] == random_feasible(mask[:1], u[:1, 1])[0]
            mutated += 1
        else:
            assert got[0] == 2
            kept += 1
        assert got[1] == d.action[1]  # not adopted: never mutated
        # without eTL's mutation, always the advice
        assert lr.adopt("kt", d, obs, mask, answers, False, 3, step)[0] == 2
    assert 10 <= mutated <= 55  # ~ 0.1 * 300 = 30 (binomial std 5.2)


# ------------------------------------------------------------------ AdHoc
def adhoc_answers(gives, actions):
    g = np.array(gives, bool)
    return Answers(g, np.array(actions, np.int64), np.zeros(g.shape, np.int64), np.zeros(g.shape))


def test_adhoc_once_per_state_per_episode_and_ask_budget():
    tc = TransferConfig(adhoc_v_ask=0.0, adhoc_ask_budget=2)  # P_ask = 1 ** -sqrt(n) = 1
    lr = make_learner(2, transfer_cfg=tc)
    s, s2 = obs_rows(0.1, 0.1), obs_rows(0.7, 0.7)
    mask = np.tile(ALL, (2, 1))
    active = np.ones(2, bool)

    def step(obs, gives_row0, t, episode=0):
        d = lr.decide(obs, mask, active, episode, t, 0.0)
        asked = lr.ask("adhoc-visit", obs, active, episode, t)
        answers = adhoc_answers([[False, gives_row0], [False, False]], [[0, 3], [0, 0]])
        answers.gives &= asked[:, None]
        return asked, lr.adopt("adhoc-visit", d, obs, mask, answers, False, episode, t), d

    asked, executed, d = step(s, True, 0)
    assert asked.tolist() == [True, True]
    assert executed[0] == 3 and executed[1] == d.action[1]
    # the ask budget is spent only where advice came back
    assert lr.ask_budget.tolist() == [1, 2]
    # same state again this episode: row 0 was advised there -> no query; row 1 got nothing -> asks again
    asked, _, _ = step(s, True, 1)
    assert asked.tolist() == [False, True]
    assert lr.ask_budget.tolist() == [1, 2]
    # a new state is asked about; advice comes back -> budget 0
    asked, _, _ = step(s2, True, 2)
    assert asked.tolist() == [True, True]
    assert lr.ask_budget.tolist() == [0, 2]
    # new episode: the advised set is forgotten, but the budget is spent for the whole training
    lr.start_episode()
    asked, _, _ = step(s, True, 0, episode=1)
    assert asked.tolist() == [False, True]
    # start_episode() resets the once-per-state rule (with budget left)
    lr2 = make_learner(1, transfer_cfg=TransferConfig(adhoc_v_ask=0.0))
    d = lr2.decide(s[:1], mask[:1], active[:1], 0, 0, 0.0)
    assert lr2.ask("adhoc-visit", s[:1], active[:1], 0, 0).tolist() == [True]
    lr2.adopt("adhoc-visit", d, s[:1], mask[:1], adhoc_answers([[True]], [[1]]), False, 0, 0)
    lr2.decide(s[:1], mask[:1], active[:1], 0, 1, 0.0)
    assert lr2.ask("adhoc-visit", s[:1], active[:1], 0, 1).tolist() == [False]
    lr2.start_episode()
    lr2.decide(s[:1], mask[:1], active[:1], 1, 0, 0.0)
    assert lr2.ask("adhoc-visit", s[:1], active[:1], 1, 0).tolist() == [True]


def test_adhoc_ask_probability_uses_visit_count_and_keyed_draw():
    lr = make_learner(1)
    s = obs_rows(0.4)
    mask = np.tile(ALL, (1, 1))
    one = np.ones(1, bool)
    # n(s) = 0: P_ask = 1 -> always
    assert all(lr.ask("adhoc-td", s, one, 0, t)[0] for t in range(20))
    for t in range(4):  # four visits of s, counted at the end of each step
        lr.decide(s, mask, one, 0, t, 0.0)
        end(lr, ADHOC_TD, transitions([0.0], [0], [False], obs=s), one, step=t)
    # n(s) = 4: P_ask = 1.5 ** -2 = 1 / 2.25 = 0.4444
    asks = []
    for t in range(4, 404):
        lr.decide(s, mask, one, 0, t, 0.0)
        got = lr.ask("adhoc-td", s, one, 0, t)[0]
        u = uniforms(0, 0, 0, t, Purpose.ASK, 1)[0]
        assert got == (u < 1 / 2.25)
        asks.append(got)
    assert 0.36 < np.mean(asks) < 0.53  # 400 draws: std 0.025
    # an inactive learner never asks
    assert not lr.ask("adhoc-td", s, np.zeros(1, bool), 0, 5)[0]


def visit(lr, row, obs_row, times, phase=ADHOC_VISIT):
    b = len(lr.tau)
    obs = np.tile(obs_row, (b, 1))
    acted = np.zeros(b, bool)
    acted[row] = True
    for t in range(times):
        lr.decide(obs, np.tile(ALL, (b, 1)), acted, 0, 1000 + t, 0.0)
        end(lr, phase, transitions([0.0] * b, [0] * b, [False] * b, obs=obs), acted, step=1000 + t)


def test_adhoc_visit_give_never_at_zero_or_one_visit_then_by_probability():
    tc = TransferConfig(adhoc_v_give_visit=1e300)  # n >= 2: 1 - (1e300) ** -log2(n) = 1 - 1e-300 = 1.0
    lr = make_learner(2, transfer_cfg=tc, batch_size=100)
    const_q(lr.online, 1, [0.1, 0.9, 0.3, 0.95, 0.2])
    s = obs_rows(0.25)
    mask = np.tile([True, True, True, False, False], (2, 1))
    ask = dict(successes=np.zeros(2, np.int64), significance=np.zeros(2), advisee=np.array([1, 0]),
               valid=np.array([False, True]), episode=0, step=0)
    obs = np.tile(s, (2, 1))
    assert lr.answer("adhoc-visit", obs, mask, **ask).gives.tolist() == [False, False]  # n = 0
    visit(lr, 1, s, 1)
    assert lr.answer("adhoc-visit", obs, mask, **ask).gives.tolist() == [False, False]  # n = 1: 1 - 1.4^0 = 0
    visit(lr, 1, s, 1)
    ans = lr.answer("adhoc-visit", obs, mask, **ask)  # n = 2
    assert ans.gives.tolist() == [False, True]
    assert ans.action[1] == 1  # greedy over the advisee's mask (0.95 at action 3 is masked)
    # with the paper's v_b = 0.4 at n = 4: P_give = 1 - 1/1.96 = 0.4898, drawn by (advisor, advisee) key
    lr4 = make_learner(3)
    visit(lr4, 2, s, 4)
    obs3 = np.tile(s, (3, 1))
    gives = []
    for t in range(300):
        ans = lr4.answer("adhoc-visit", obs3, np.tile(ALL, (3, 1)), np.zeros(3, np.int64), np.zeros(3),
                         np.array([1, 2, 1]), np.array([False, False, True]), 0, t)
        u = uniforms(0, 2, 0, t, Purpose.GIVE, 3)[1]  # advisor 2's draw for advisee 1
        assert ans.gives[2] == (u < 1 - 1 / 1.96)
        gives.append(ans.gives[2])
        lr4._pending_given[:] = 0  # these answers are not committed (no end_step): keep the budget out of it
    assert 0.40 < np.mean(gives) < 0.58


def test_adhoc_give_budget_checked_at_previous_step_and_spent_per_advice():
    tc = TransferConfig(adhoc_v_give_visit=1e300, adhoc_give_budget=3)
    lr = make_learner(3, transfer_cfg=tc, batch_size=100)
    s = obs_rows(0.25)
    visit(lr, 2, s, 2)
    obs = np.tile(s, (3, 1))
    mask = np.tile(ALL, (3, 1))
    zeros = (np.zeros(3, np.int64), np.zeros(3))

    def answer_both(t):
        # advisor row 2 answers advisee 0, then advisee 1, in the same step
        a = lr.answer("adhoc-visit", obs, mask, *zeros, np.array([0, 0, 0]), np.array([False, False, True]), 0, t)
        b = lr.answer("adhoc-visit", obs, mask, *zeros, np.array([1, 1, 1]), np.array([False, False, True]), 0, t)
        return a.gives[2], b.gives[2]

    def close_step(t):
        lr.decide(obs, mask, np.zeros(3, bool), 0, t, 0.0)
        end(lr, ADHOC_VISIT, transitions([0.0] * 3, [0] * 3, [False] * 3, obs=obs), np.zeros(3, bool), step=t)

    assert answer_both(0) == (True, True)
    assert lr.give_budget.tolist() == [3, 3, 3]  # staged
    close_step(0)
    assert lr.give_budget.tolist() == [3, 3, 1]  # 3 - 2 advices given
    # budget 1 at the end of the previous step: both queries of this step are answered, then it is 0
    assert answer_both(1) == (True, True)
    close_step(1)
    assert lr.give_budget.tolist() == [3, 3, 0]
    assert answer_both(2) == (False, False)


def test_adhoc_td_spread_over_advisee_feasible_actions():
    tc = TransferConfig(adhoc_v_give_td=1e300)
    lr = make_learner(2, transfer_cfg=tc, batch_size=100)
    const_q(lr.online, 1, [0.1, 0.6, 0.6, 0.95, 0.2])
    s = obs_rows(0.25)
    visit(lr, 1, s, 1, phase=ADHOC_TD)
    obs = np.tile(s, (2, 1))
    args = (np.zeros(2, np.int64), np.zeros(2), np.array([1, 0]), np.array([False, True]), 0, 0)
    # feasible {1, 2}: spread |0.6 - 0.6| = 0 -> P_give = 1 - (1e300) ** 0 = 0, never
    narrow = np.tile([False, True, True, False, False], (2, 1))
    assert lr.answer("adhoc-td", obs, narrow, *args).gives.tolist() == [False, False]
    # all feasible: spread 0.95 - 0.1 = 0.85, n = 1 -> P = 1 - 1e300 ** -0.85 = 1 -> always
    ans = lr.answer("adhoc-td", obs, np.tile(ALL, (2, 1)), *args)
    assert ans.gives.tolist() == [False, True]
    assert ans.action[1] == 3
    # n = 0 (another state): never
    other = np.tile(obs_rows(0.9), (2, 1))
    assert lr.answer("adhoc-td", other, np.tile(ALL, (2, 1)), *args).gives.tolist() == [False, False]


def test_visit_counts_only_for_acting_learners_in_adhoc_phases():
    lr = make_learner(2, batch_size=100)
    s = obs_rows(0.5, 0.5)
    key = lr.visits.keys(s)
    lr.decide(s, np.tile(ALL, (2, 1)), np.ones(2, bool), 0, 0, 0.0)
    end(lr, REPLAY, transitions([0, 0], [0, 0], [False, False], obs=s), np.array([True, True]))
    assert lr.visits.get(key).tolist() == [0, 0]  # not an AdHoc phase
    lr.decide(s, np.tile(ALL, (2, 1)), np.ones(2, bool), 0, 1, 0.0)
    end(lr, ADHOC_VISIT, transitions([0, 0], [0, 0], [False, False], obs=s), np.array([True, False]), step=1)
    assert lr.visits.get(key).tolist() == [1, 0]


def test_adhoc_adopt_majority_vote_ties_to_lowest():
    lr = make_learner(4, transfer_cfg=TransferConfig(adhoc_v_ask=0.0))
    obs = obs_rows(0.1, 0.2, 0.3, 0.4)
    mask = np.tile(ALL, (4, 1))
    d = lr.decide(obs, mask, np.ones(4, bool), 0, 0, 0.0)
    answers = adhoc_answers(
        [[False, True, True, True], [True, False, True, True], [True, True, False, False], [False] * 4],
        [[0, 4, 2, 4], [3, 0, 1, 1], [2, 4, 0, 0], [1, 1, 1, 1]],
    )
    # row 0: votes 4, 2, 4 -> 4; row 1: 3, 1, 1 -> 1; row 2: 2, 4 -> tie -> 2; row 3: none -> own
    got = lr.adopt("adhoc-visit", d, obs, mask, answers, False, 0, 0)
    assert got.tolist() == [4, 1, 2, d.action[3]]
    assert lr.ask_budget.tolist() == [999, 999, 999, 1000]


# --------------------------------------------------------- batch independence
def drive(lr, rows_of_seed1, steps, phase, rng_obs, hidden_learn=True):
    """Feed the same per-(seed 1) inputs to a learner whose seed-1 rows are ``rows_of_seed1``."""
    b = len(lr.tau)
    qs = []
    for t in range(steps):
        obs1 = rng_obs[t]
        obs = np.tile(obs1[0], (b, 1)).astype(np.float32)
        obs[rows_of_seed1] = obs1
        mask = np.tile(ALL, (b, 1))
        # the other seeds' rows act on some steps only, so that the learner runs with all rows, most
        # rows and few rows learning (whatever paths it takes for those)
        acted = np.zeros(b, bool)
        acted[:2] = t % 4 != 3
        acted[4:6] = t % 2 == 0
        acted[rows_of_seed1] = True
        d = lr.decide(obs, mask, acted, 0, t, 0.3)
        qs.append(d.q[rows_of_seed1].copy())
        own = Transitions(obs, d.action, np.full(b, 0.1 * (t % 5), np.float32), obs[:, ::-1].copy(), mask,
                          np.full(b, t % 7 == 6))
        lr.end_step(phase, own, acted, [], np.zeros(b, bool), obs, 0, t)
    return np.array(qs)


def _learner_pair(obs_dim, hidden, batch_size, steps=40):
    big = make_learner(seeds=[0, 0, 1, 1, 2, 2], agents=[0, 1, 0, 1, 0, 1], n_agents=2, obs_dim=obs_dim,
                       hidden=hidden, batch_size=batch_size, buffer_size=64, target_sync=5)
    small = make_learner(seeds=[1, 1], agents=[0, 1], n_agents=2, obs_dim=obs_dim, hidden=hidden,
                         batch_size=batch_size, buffer_size=64, target_sync=5)
    rng = np.random.default_rng(5)
    obs = rng.random((steps, 2, obs_dim)).astype(np.float32)
    return big, small, obs


def test_learner_replay_rows_equal_alone(one_thread):
    # replay minibatch 32: per-network slices of 32 x 32 hidden and 32 x 5 outputs
    # 100 steps; a row learns at each of its acting steps from its 32nd on (buffer holds 32):
    #   seed 1 acts every step:         100 - 31 = 69 updates (steps 31..99)
    #   seed 0 acts when t % 4 != 3:     75 - 31 = 44 updates (from step 41)
    #   seed 2 acts on even steps:       50 - 31 = 19 updates (from step 62)
    # so the big learner updates 2, 4 or 6 of its 6 rows at a time
    big, small, obs = _learner_pair(obs_dim=8, hidden=32, batch_size=32, steps=100)
    drive(big, [2, 3], 100, REPLAY, obs)
    drive(small, [0, 1], 100, REPLAY, obs)
    assert big.tau.tolist() == [44, 44, 69, 69, 19, 19]
    assert big.tau[2:4].tolist() == small.tau.tolist()
    for p, q in zip(big.online.tensors(), small.online.tensors()):
        assert torch.equal(p[2:4], q)
    for p, q in zip(big.target.tensors(), small.target.tensors()):
        assert torch.equal(p[2:4], q)


def test_learner_q_values_and_online_rows_equal_alone(one_thread):
    # hidden 36, one observation per network: the K = 1 shapes of decide() and of online learning
    # (regression: torch.sigmoid's scalar tail made these depend on the batch a row sits in)
    big, small, obs = _learner_pair(obs_dim=28, hidden=36, batch_size=32)
    q_big = drive(big, [2, 3], 40, ONLINE, obs)
    q_small = drive(small, [0, 1], 40, ONLINE, obs)
    same_q = np.array_equal(q_big, q_small)
    same_weights = all(torch.equal(p[2:4], q) for p, q in zip(big.online.tensors(), small.online.tensors()))
    assert same_q and same_weights


# ------------------------------------------------------------ engine, end to end
@pytest.fixture
def one_thread():
    """Small tensors only here, so no op is split across threads anyway; one thread keeps the test fast
    when other jobs load the machine (OpenMP workers spinning on 2 busy cores cost ~10 ms per tiny op)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _engine_available() -> bool:
    from env_server.mnt_core import MNTBatch

    return hasattr(MNTBatch, "feasible_mask")


@pytest.mark.skipif(not _engine_available(),
                    reason="env_server/mnt_core.py has no MNTBatch.feasible_mask yet (another engineer is adding it); "
                           "launch/sweep/engine.py needs it for the next-state mask of every transition")
@pytest.mark.parametrize("name", ["idqn", "metl-es", "etl", "kt-hybrid"])
def test_engine_seed_batch_independence(name, one_thread):
    """Seed 1 run beside seed 0 gives exactly the episodes of seed 1 run alone."""
    from agent_node.methods import make_method
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    n_episodes = 6
    env_cfg = scenario_config("3a5m")
    method = make_method(name, n_episodes, 3 if name == "kt-hybrid" else None)  # kt-hybrid: boosting from 3
    both = SweepEngine(env_cfg, method, n_episodes, [0, 1])
    alone = SweepEngine(env_cfg, method, n_episodes, [1])
    for episode in range(n_episodes):
        rb, ra = both.run_episode(episode), alone.run_episode(episode)
        assert rb.outcomes[1].tolist() == ra.outcomes[0].tolist(), f"episode {episode}"
        assert rb.messages[1].tolist() == ra.messages[0].tolist(), f"episode {episode}"
        assert rb.deliveries[1] == ra.deliveries[0]
        assert rb.agent_steps[1] == ra.agent_steps[0]
    assert both.learner.tau[3:].tolist() == alone.learner.tau.tolist()
    assert alone.learner.tau.min() > 0  # the episodes did learn
