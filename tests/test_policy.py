"""Epsilon schedule and action choice over feasible actions (docs/spec.md section 2)."""

from __future__ import annotations

import numpy as np
import pytest

from agent_node.policy import epsilon, epsilon_greedy, greedy, random_feasible


def test_epsilon_schedule_end_points_and_midpoint():
    # eps(e) = 0.5 - 0.495 * e / (N - 1)
    assert epsilon(0, 100_000) == 0.5
    assert epsilon(99_999, 100_000) == pytest.approx(0.005, abs=1e-15)
    # N = 101: e = 50 is the midpoint, 0.5 - 0.495 / 2 = 0.2525
    assert epsilon(50, 101) == pytest.approx(0.2525, abs=1e-15)
    # N = 11, e = 2: 0.5 - 0.495 * 2 / 10 = 0.5 - 0.099 = 0.401
    assert epsilon(2, 11) == pytest.approx(0.401, abs=1e-15)
    # linear: equal steps
    e = np.array([epsilon(i, 11) for i in range(11)])
    np.testing.assert_allclose(np.diff(e), -0.0495, atol=1e-15)


def test_epsilon_single_episode_and_custom_ends():
    assert epsilon(0, 1) == 0.5
    # start 1.0, end 0.0, N = 5: e = 1 -> 1 - 1 * 1/4 = 0.75
    assert epsilon(1, 5, start=1.0, end=0.0) == 0.75


def test_greedy_ties_go_to_lowest_feasible_action():
    q = np.array([[0.1, 0.7, 0.3, 0.7, 0.2],   # tie between 1 and 3 -> 1
                  [0.9, 0.7, 0.3, 0.7, 0.2],   # 0 is best but masked -> tie 1, 3 -> 1
                  [0.9, 0.8, 0.3, 0.7, 0.95],  # 4 best but masked; 0, 1 masked -> 3
                  [0.5, 0.5, 0.5, 0.5, 0.5]])  # all tied, 0 masked -> 1
    mask = np.array([[True] * 5,
                     [False, True, True, True, True],
                     [False, False, True, True, False],
                     [False, True, True, True, True]])
    assert greedy(q, mask).tolist() == [1, 1, 3, 1]


def test_greedy_never_picks_a_masked_action_even_with_large_q():
    q = np.array([[10.0, -1.0, -2.0, -3.0, -4.0]])
    assert greedy(q, np.array([[False, False, False, False, True]])).tolist() == [4]
    # no feasible action: 0 by convention
    assert greedy(q, np.zeros((1, 5), dtype=bool)).tolist() == [0]


def test_random_feasible_maps_u_to_kth_feasible_action():
    # feasible {0, 2, 4}, k = 3: u in [0, 1/3) -> 0, [1/3, 2/3) -> 2, [2/3, 1) -> 4
    mask = np.tile(np.array([True, False, True, False, True]), (7, 1))
    u = np.array([0.0, 0.3333, 1 / 3, 0.5, 0.6666, 2 / 3, 0.999999])
    assert random_feasible(mask, u).tolist() == [0, 0, 2, 2, 2, 4, 4]


def test_random_feasible_other_masks():
    # feasible {1, 3}: u < 0.5 -> 1, else 3; single feasible {2}: always 2; none: 0
    mask = np.array([[False, True, False, True, False]] * 2
                    + [[False, False, True, False, False]] * 2 + [[False] * 5])
    u = np.array([0.49, 0.5, 0.0, 0.99, 0.7])
    assert random_feasible(mask, u).tolist() == [1, 3, 2, 2, 0]
    # all five feasible: floor(5u)
    full = np.ones((5, 5), dtype=bool)
    assert random_feasible(full, np.array([0.19, 0.2, 0.41, 0.79, 0.8])).tolist() == [0, 1, 2, 3, 4]


def test_random_feasible_is_uniform_over_feasible_actions():
    mask = np.tile(np.array([False, True, True, False, True]), (30_000, 1))
    u = (np.arange(30_000) + 0.5) / 30_000  # evenly spread u
    counts = np.bincount(random_feasible(mask, u), minlength=5)
    assert counts.tolist() == [0, 10_000, 10_000, 0, 10_000]


def test_epsilon_greedy_explores_only_when_u0_below_eps():
    q = np.array([[0.1, 0.9, 0.2, 0.3, 0.4]] * 4)
    mask = np.array([[True, True, True, False, True]] * 4)
    # u0 < eps -> random feasible by u1 (k = 4 feasible {0, 1, 2, 4}: u1 = 0.9 -> 4th -> action 4)
    # u0 == eps -> greedy (strict), u0 > eps -> greedy (action 1)
    u = np.array([[0.1, 0.9], [0.2, 0.9], [0.3, 0.9], [0.0, 0.0]])
    assert epsilon_greedy(q, mask, 0.2, u).tolist() == [4, 1, 1, 0]
    # eps = 0: always greedy; eps = 1: always random
    assert epsilon_greedy(q, mask, 0.0, u).tolist() == [1, 1, 1, 1]
    assert epsilon_greedy(q, mask, 1.0, u).tolist() == [4, 4, 4, 0]
