"""The equations of the transfer rules (docs/spec.md section 3), with hand-computed numbers."""

from __future__ import annotations

import numpy as np
import pytest

from agent_node import transfer as tr
from agent_node.transfer import TransferConfig

TEXT = TransferConfig()
PRINTED = TransferConfig(scale_form="printed")
E5 = 148.4131591025766  # e**5


# ------------------------------------------------------------------ Eq. 13
def test_eq13_text_form_values():
    q = np.array([0.4, 0.4, 0.4, 0.4])
    tau = np.array([0, 5000, 10_000, 1_000_000])
    f = tr.scaled_q(q, tau, TEXT)
    # f / Q = 1 + exp(5 - 0.001 tau)
    # tau = 0:      1 + e^5  = 149.41316  -> f = 0.4 * 149.41316 = 59.765264
    # tau = 5000:   1 + e^0  = 2          -> f = 0.8
    # tau = 10,000: 1 + e^-5 = 1.0067379  -> f = 0.40269518
    # tau = 1e6:    1 + e^-995 = 1 (to double precision) -> f = Q
    np.testing.assert_allclose(f, [0.4 * (1 + E5), 0.8, 0.4 * 1.006737947, 0.4], rtol=1e-9)
    assert f[1] == 0.8  # exp(0) is exact


def test_eq13_printed_form_values():
    q = np.array([0.6, 0.6, 0.6])
    f = tr.scaled_q(q, np.array([0, 5000, 10_000]), PRINTED)
    # f = Q / (1 + exp(5 - 0.001 tau)): Q / 149.41316, Q / 2, Q / 1.0067379
    np.testing.assert_allclose(f, [0.6 / 149.4131591, 0.3, 0.6 / 1.006737947], rtol=1e-9)


def test_eq13_other_constants():
    cfg = TransferConfig(share_a=2.0, share_b=0.5)
    # tau = 4: 1 + exp(2 - 2) = 2; tau = 0: 1 + e^2 = 8.3890561
    np.testing.assert_allclose(tr.scaled_q(np.array([1.0, 1.0]), np.array([4, 0]), cfg), [2.0, 8.389056099], rtol=1e-9)


def test_scale_form_is_validated():
    with pytest.raises(ValueError):
        TransferConfig(scale_form="sigmoid")
    with pytest.raises(ValueError):
        TransferConfig(etl_mutation=1.5)


# ------------------------------------------------------------------ Eq. 12
def test_eq12_mean_over_other_agents_unheard_slots_zero():
    # n = 3: own slot and one unheard slot hold 0 -> (0 + 0.4 + 0) / 2 = 0.2
    # n = 5: (0 + 0.8 + 0 + 0 + 0.4) / 4 = 0.3
    assert tr.mean_latest_q(np.array([[0.0, 0.4, 0.0]])).tolist() == [pytest.approx(0.2)]
    assert tr.mean_latest_q(np.array([[0.0, 0.8, 0.0, 0.0, 0.4]])).tolist() == [pytest.approx(0.3)]
    # never heard from anyone: 0
    assert tr.mean_latest_q(np.zeros((2, 3))).tolist() == [0.0, 0.0]


# ------------------------------------------------------------------ Eq. 11
def test_eq11_strict_inequality():
    # text form at tau = 5000: f = 2Q. Q = 0.3 -> f = 0.6. Slots (0, 0.6, 0.6) -> Qbar = 1.2 / 2 = 0.6.
    slots = np.array([[0.0, 0.6, 0.6]] * 3)
    q = np.array([0.3, 0.3000001, 0.2999999])
    tau = np.array([5000, 5000, 5000])
    # f == Qbar -> no broadcast (strict); just above -> broadcast; just below -> none
    assert tr.share_trigger(q, tau, slots, TEXT).tolist() == [False, True, False]


def test_eq11_text_shares_early_printed_does_not():
    # tau = 0, Q = 0.1, Qbar = (0.5 + 0.5) / 2 = 0.5:
    #   text:    0.1 * 149.41 = 14.94 > 0.5 -> share
    #   printed: 0.1 / 149.41 = 0.00067 < 0.5 -> no share
    slots = np.array([[0.5, 0.0, 0.5]])
    assert tr.share_trigger(np.array([0.1]), np.array([0]), slots, TEXT).tolist() == [True]
    assert tr.share_trigger(np.array([0.1]), np.array([0]), slots, PRINTED).tolist() == [False]
    # late (tau = 20,000: f/Q = 1 + e^-15 ~ 1): text shares only when Q > Qbar
    late = np.array([20_000, 20_000])
    assert tr.share_trigger(np.array([0.49, 0.51]), late, np.vstack([slots, slots]), TEXT).tolist() == [False, True]


# --------------------------------------------------------- self-significance
def test_self_significance():
    # h = Q / M: 0.3 / 0.6 = 0.5; 0.6 / 0.6 = 1; M = 0 -> 0
    h = tr.self_significance(np.array([0.3, 0.6, 0.2]), np.array([0.6, 0.6, 0.0]))
    assert h.tolist() == [0.5, 1.0, 0.0]


def test_advisor_significance_uses_max_of_M_and_Q():
    # h_j = Q / max(M_j, Q): 0.4 / max(0.8, 0.4) = 0.5; 0.9 / max(0.8, 0.9) = 1; M = 0 -> 0.3/0.3 = 1
    h = tr.advisor_significance(np.array([0.4, 0.9, 0.3]), np.array([0.8, 0.8, 0.0]))
    assert h.tolist() == [0.5, 1.0, 1.0]


# ------------------------------------------------------------------ Eq. 14
def test_eq14_both_conditions_strict():
    l_i = np.array([2, 2, 2, 2, 0])
    h_i = np.array([0.5, 0.5, 0.5, 0.5, 0.0])
    l_j = np.array([3, 2, 3, 1, 1])
    h_j = np.array([0.6, 0.6, 0.5, 0.9, 0.1])
    # (2<3, .5<.6) yes; l equal -> no; h equal -> no; l_j smaller -> no; (0<1, 0<.1) yes
    assert tr.advice_qualifies(l_i, h_i, l_j, h_j).tolist() == [True, False, False, False, True]


# ------------------------------------------------------------------ Eq. 15
def test_eq15_rank_by_l_times_h():
    qualified = np.array([[True, True, True, True]])
    l = np.array([[3, 2, 6, 1]])
    h = np.array([[0.5, 0.9, 0.2, 1.0]])
    # R ~ l*h = 1.5, 1.8, 1.2, 1.0 -> advisor 1 (max l normaliser 6 is common: 0.25, 0.3, 0.2, 0.1667)
    assert tr.rank_advice(qualified, l, h).tolist() == [1]


def test_eq15_ties_to_lowest_advisor_and_unqualified_ignored():
    l = np.array([[3, 2, 6, 10], [3, 2, 6, 10], [3, 2, 6, 10]])
    h = np.array([[0.5, 0.75, 0.25, 0.9], [0.5, 0.75, 0.25, 0.9], [0.5, 0.75, 0.25, 0.9]])
    qualified = np.array([[True, True, True, False],    # 1.5, 1.5, 1.5 (9.0 unqualified) -> tie -> 0
                          [False, True, True, False],   # 1.5, 1.5 -> 1
                          [False, False, False, False]])  # none -> -1
    assert tr.rank_advice(qualified, l, h).tolist() == [0, 1, -1]


# ------------------------------------------------------------ eTL mutation
def test_etl_mutation_only_when_adopted_and_u_below_p():
    action = np.array([1, 1, 1, 1, 1])
    adopted = np.array([True, True, False, True, False])
    mask = np.array([[True, False, True, False, True]] * 5)  # feasible {0, 2, 4}
    u = np.array([[0.05, 0.9],   # adopted, 0.05 < 0.1 -> random feasible: floor(0.9 * 3) = 2 -> action 4
                  [0.1, 0.9],    # u0 == p: no mutation (strict)
                  [0.0, 0.9],    # not adopted: never mutated
                  [0.0999, 0.1],  # adopted, mutated: floor(0.3) = 0 -> action 0
                  [0.5, 0.5]])
    got = tr.mutate_advice(action, adopted, mask, u, 0.1)
    assert got.tolist() == [4, 1, 1, 0, 1]


# ------------------------------------------------------------------ AdHoc
def test_adhoc_ask_probability():
    # (1 + 0.5) ** -sqrt(n): n = 0 -> 1; n = 1 -> 1/1.5; n = 4 -> 1.5^-2 = 1/2.25 = 0.444...; n = 9 -> 1/3.375
    p = tr.adhoc_ask_probability(np.array([0, 1, 4, 9]), 0.5)
    np.testing.assert_allclose(p, [1.0, 1 / 1.5, 1 / 2.25, 1 / 3.375], rtol=1e-12)
    assert p[0] == 1.0


def test_adhoc_visit_give_probability():
    # 1 - 1.4 ** -log2(n): n = 0 -> 0 (never); n = 1 -> 1 - 1.4^0 = 0; n = 2 -> 1 - 1/1.4 = 0.285714;
    # n = 4 -> 1 - 1.4^-2 = 1 - 1/1.96 = 0.489796; n = 8 -> 1 - 1/2.744 = 0.635569
    p = tr.adhoc_visit_give_probability(np.array([0, 1, 2, 4, 8]), 0.4)
    np.testing.assert_allclose(p, [0.0, 0.0, 1 - 1 / 1.4, 1 - 1 / 1.96, 1 - 1 / 2.744], rtol=1e-12, atol=1e-15)
    assert p[0] == 0.0 and p[1] == 0.0


def test_adhoc_td_give_probability_spread_over_feasible_only():
    q = np.array([[0.2, 0.9, 0.5, 0.1, 0.6]] * 4)
    mask = np.array([[False, True, True, False, True]] * 3 + [[True] * 5])
    n = np.array([4, 0, 1, 4])
    # feasible {1, 2, 4}: spread = 0.9 - 0.5 = 0.4 (all five would give 0.9 - 0.1 = 0.8)
    # n = 4: 1 - 2.5 ** (-2 * 0.4) = 1 - 2.5^-0.8 = 1 - exp(-0.8 * 0.916291) = 1 - 0.480450 = 0.519550
    # n = 0: 0 (never); n = 1: 1 - 2.5^-0.4 = 1 - 0.693145 = 0.306855
    # all feasible, n = 4: 1 - 2.5^-1.6 = 1 - 0.230832 = 0.769168
    p = tr.adhoc_td_give_probability(n, q, mask, 1.5)
    np.testing.assert_allclose(p, [0.519550, 0.0, 0.306855, 0.769168], atol=2e-6)
    assert p[1] == 0.0


def test_adhoc_td_single_feasible_action_gives_never():
    # one feasible action: spread 0 -> 1 - 2.5^0 = 0, whatever n
    q = np.array([[0.2, 0.9, 0.5, 0.1, 0.6]])
    mask = np.array([[False, True, False, False, False]])
    assert tr.adhoc_td_give_probability(np.array([100]), q, mask, 1.5).tolist() == [0.0]


def test_majority_vote_ties_to_lowest_action():
    actions = np.array([[3, 1, 3, 1],    # 2 votes each for 1 and 3 -> 1
                        [4, 4, 2, 2],    # valid: 4, 4, 2 -> 4
                        [0, 2, 2, 0],    # valid: only the 2 at column 1 -> 2
                        [1, 1, 1, 1]])   # nothing valid -> -1
    valid = np.array([[True, True, True, True],
                      [True, True, True, False],
                      [False, True, False, False],
                      [False, False, False, False]])
    assert tr.majority_vote(actions, valid).tolist() == [1, 4, 2, -1]
