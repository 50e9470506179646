"""The vectorised MNT core against docs/spec.md section 1, on layouts whose readings are worked out by hand.

Conventions (docs/spec.md section 1): 16 x 16, x right, y down; bearing 0 = N (y - 1), clockwise, 2 = E, 4 = S,
6 = W. Action a turns (a - 2) * 45 degrees, then moves. Sonar slots (left .. right) are the
absolute directions (bearing + 6 + k) % 8 for k = 0..4; ``r`` counts cells from the agent to the
first mine (agent) or off-field cell, the reading is 1 / r. Observation: 5 mine sonar,
5 complements, 5 agent sonar, 5 complements, 8 one-hot of (8 + target_bearing - bearing) % 8.

First bearings come from the target's position (snapped to N/S/E/W); where a test needs
another bearing it starts the agent one cell back and turns it with its first action.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent_node import kernel

from env_server.mnt_core import (
    OUTCOME_NAMES,
    SCENARIOS,
    MNTBatch,
    MNTConfig,
    Outcome,
    scenario_config,
)
from protocol.keyed_random import FIELD, Purpose, random_bits

A, T, M, C, TO = Outcome.ACTIVE, Outcome.TARGET, Outcome.MINE, Outcome.COLLISION, Outcome.TIMEOUT
N, NE, E, SE, S, SW, W, NW = range(8)
LEFT2, LEFT, AHEAD, RIGHT, RIGHT2 = range(5)  # actions: turn -90, -45, 0, +45, +90


def one_field(agents, target, mines=(), **cfg) -> MNTBatch:
    """A batch of one field with this layout (cells as (x, y)); the immediate reward and terminal collisions
    unless ``cfg`` says otherwise (the hand-computed rewards below are of that reading)."""
    config = MNTConfig(n_agents=len(agents), n_mines=len(mines), **({"reward_mode": "immediate",
                                                                       "collision": "terminal"} | cfg))
    batch = MNTBatch(config, 1)
    batch.reset_layout([list(map(list, agents))], [list(target)], [list(map(list, mines))])
    return batch


def sonar(values) -> np.ndarray:
    """Readings 1 / r for the hand-counted distances r."""
    return np.float32(1.0) / np.asarray(values, dtype=np.float32)


def check_obs(obs_row, mine_r, agent_r, rel_bearing, agent_sonar=True):
    """One agent's observation against hand-counted distances and relative target bearing."""
    mine = sonar(mine_r)
    expected = [mine, 1 - mine]
    if agent_sonar:
        agent = sonar(agent_r)
        expected += [agent, 1 - agent]
    onehot = np.zeros(8, dtype=np.float32)
    onehot[rel_bearing] = 1
    expected.append(onehot)
    np.testing.assert_allclose(obs_row, np.concatenate(expected), rtol=0, atol=1e-7)


# ----------------------------------------------------------------------------- sonar: walls
def test_wall_sonar_facing_north():
    # Agent at (3, 5), target (3, 0) straight north: first bearing N; slots W, NW, N, NE, E.
    # W: x = 3 -> off-field at x = -1, r = 4; NW: min(x + 1, y + 1) = min(4, 6) = 4;
    # N: y + 1 = 6; NE: min(16 - 3, 6) = 6; E: 16 - 3 = 13. No agents: agent sonar = walls.
    b = one_field([(3, 5)], (3, 0))
    assert b.bearing[0, 0] == N
    check_obs(b.observe()[0, 0], [4, 4, 6, 6, 13], [4, 4, 6, 6, 13], rel_bearing=0)


def test_wall_sonar_facing_south_east_west():
    # South: target (3, 12). Slots E, SE, S, SW, W: E 13; SE min(13, 16 - 5 = 11) = 11; S 11;
    # SW min(4, 11) = 4; W 4. Target bearing S = bearing: relative 0.
    b = one_field([(3, 5)], (3, 12))
    assert b.bearing[0, 0] == S
    check_obs(b.observe()[0, 0], [13, 11, 11, 4, 4], [13, 11, 11, 4, 4], 0)
    # East: target (10, 5). Slots N, NE, E, SE, S: 6, min(13, 6) = 6, 13, min(13, 11) = 11, 11.
    b = one_field([(3, 5)], (10, 5))
    assert b.bearing[0, 0] == E
    check_obs(b.observe()[0, 0], [6, 6, 13, 11, 11], [6, 6, 13, 11, 11], 0)
    # West: target (0, 5). Slots S, SW, W, NW, N: 11, min(4, 11) = 4, 4, min(4, 6) = 4, 6.
    b = one_field([(3, 5)], (0, 5))
    assert b.bearing[0, 0] == W
    check_obs(b.observe()[0, 0], [11, 4, 4, 4, 6], [11, 4, 4, 4, 6], 0)


def test_wall_sonar_diagonal_bearings():
    # From (4, 6) facing N (target (4, 0)), turn left 45 to NW and move to (3, 5).
    # NW slots SW, W, NW, N, NE: min(4, 16 - 5) = 4, 4, min(4, 6) = 4, 6, min(13, 6) = 6.
    # Target (4, 0) from (3, 5): dx = +1, dy = -5 -> NE (1); relative (8 + 1 - 7) % 8 = 2.
    b = one_field([(4, 6)], (4, 0))
    reward = b.step([[LEFT]])
    assert (b.x[0, 0], b.y[0, 0], b.bearing[0, 0]) == (3, 5, NW)
    check_obs(b.observe()[0, 0], [4, 4, 4, 6, 6], [4, 4, 4, 6, 6], 2)
    # Immediate reward: Chebyshev distance max(1, 5) = 5 -> 1 / 6.
    np.testing.assert_allclose(reward[0, 0], 1 / 6, rtol=1e-6)

    # From (2, 4) facing S (target (2, 15)), turn left 45 (clockwise -45: S -> SE) to (3, 5).
    # SE slots NE, E, SE, S, SW: 6, 13, min(13, 11) = 11, 11, 4.
    # Target (2, 15) from (3, 5): dx = -1, dy = +10 -> SW (5); relative (8 + 5 - 3) % 8 = 2.
    b = one_field([(2, 4)], (2, 15))
    b.step([[LEFT]])
    assert (b.x[0, 0], b.y[0, 0], b.bearing[0, 0]) == (3, 5, SE)
    check_obs(b.observe()[0, 0], [6, 13, 11, 11, 4], [6, 13, 11, 11, 4], 2)


# ----------------------------------------------------------------------------- sonar: mines
# An agent at (7, 7) with one mine on each of the 8 rays, at hand-picked distances r:
RAY_CELLS = {
    N: (7, 4),  # r = 3
    NE: (9, 5),  # r = 2
    E: (12, 7),  # r = 5
    SE: (11, 11),  # r = 4
    S: (7, 13),  # r = 6
    SW: (6, 8),  # r = 1
    W: (0, 7),  # r = 7 (the wall would give 8)
    NW: (5, 5),  # r = 2
}
RAY_R = {N: 3, NE: 2, E: 5, SE: 4, S: 6, SW: 1, W: 7, NW: 2}
# Distractors: a second object behind the first on the N ray, one off every ray (dx 1, dy -4).
EXTRA_CELLS = [(7, 2), (8, 3)]


@pytest.mark.parametrize(
    "target, bearing, slots",
    [
        ((7, 0), N, (W, NW, N, NE, E)),  # target straight north: bearing N
        ((7, 15), S, (E, SE, S, SW, W)),  # target straight south: bearing S
        ((15, 7), E, (N, NE, E, SE, S)),
        ((1, 7), W, (S, SW, W, NW, N)),
    ],
)
def test_mine_sonar_in_all_directions(target, bearing, slots):
    mines = list(RAY_CELLS.values()) + EXTRA_CELLS
    if target in mines:  # (15, 7) and (1, 7) are off the rays' mines; (7, 0) and (7, 15) too
        pytest.fail("bad test layout")
    b = one_field([(7, 7)], target, mines)
    assert b.bearing[0, 0] == bearing
    # Agent sonar: no other agent, so the walls: W 8, NW 8, N 8, NE min(9, 8) = 8, E 9,
    # SE min(9, 9) = 9, S 9, SW min(8, 9) = 8 (agent at (7, 7) of a 16 x 16 field).
    walls = {N: 8, NE: 8, E: 9, SE: 9, S: 9, SW: 8, W: 8, NW: 8}
    check_obs(b.observe()[0, 0], [RAY_R[d] for d in slots], [walls[d] for d in slots], 0)


def test_agent_sonar_in_all_directions():
    # The same cells hold agents instead of mines; agent_0 at (7, 7) faces N (target (7, 0)).
    others = list(RAY_CELLS.values()) + EXTRA_CELLS
    b = one_field([(7, 7)] + others, (7, 0))
    assert b.bearing[0, 0] == N
    obs = b.observe()[0, 0]
    # Mine sonar: no mines, walls W 8, NW 8, N 8, NE 8, E 9. Agent sonar: W 7, NW 2, N 3, NE 2, E 5.
    check_obs(obs, [8, 8, 8, 8, 9], [7, 2, 3, 2, 5], 0)
    # agent_0 turned S (target south): agents E 5, SE 4, S 6, SW 1, W 7.
    b = one_field([(7, 7)] + others, (7, 15))
    assert b.bearing[0, 0] == S
    check_obs(b.observe()[0, 0], [9, 9, 9, 8, 8], [5, 4, 6, 1, 7], 0)


def test_agent_sonar_ignores_mines_and_mine_sonar_ignores_agents():
    # agent_0 at (7, 7) facing N (target (7, 0)); a mine at (7, 5) (r = 2 ahead), agent_1 at
    # (4, 7) (r = 3 to the left, W). Mine sonar ahead 2, left wall 8; agent sonar left 3, ahead wall 8.
    b = one_field([(7, 7), (4, 7)], (7, 0), [(7, 5)])
    check_obs(b.observe()[0, 0], [8, 8, 2, 8, 9], [3, 8, 8, 8, 9], 0)


# ----------------------------------------------------------------------------- target bearing
def test_target_bearing_in_every_sector():
    # One agent at (7, 7) per field, a target in each sector. The 8-way bearing comes from the
    # signs of (dx, dy), not the angle: (10, 1) is NE although nearer north in angle.
    # First bearing snaps N/S: NE, NW -> N; SE, SW -> S. Relative = (8 + tb - first) % 8.
    cases = [
        ((7, 2), N, N, 0),
        ((10, 1), NE, N, 1),
        ((15, 7), E, E, 0),
        ((8, 15), SE, S, 7),  # (8 + 3 - 4) % 8
        ((7, 9), S, S, 0),
        ((0, 14), SW, S, 1),  # (8 + 5 - 4) % 8
        ((2, 7), W, W, 0),
        ((6, 0), NW, N, 7),  # (8 + 7 - 0) % 8
    ]
    config = MNTConfig(n_agents=1, n_mines=0)
    b = MNTBatch(config, len(cases))
    b.reset_layout([[(7, 7)]] * len(cases), [c[0] for c in cases], np.zeros((len(cases), 0, 2)))
    obs = b.observe()
    for f, (target, _tb, first, rel) in enumerate(cases):
        assert b.bearing[f, 0] == first, target
        expected = np.zeros(8, dtype=np.float32)
        expected[rel] = 1
        np.testing.assert_array_equal(obs[f, 0, 20:], expected, err_msg=str(target))


def test_target_bearing_follows_the_agents_turns():
    # Agent (7, 9) facing N (target (7, 2)). Turn +90 (E) and move to (8, 9): target (7, 2) is
    # at dx = -1, dy = -7 -> NW (7); relative (8 + 7 - 2) % 8 = 5 (behind-left).
    b = one_field([(7, 9)], (7, 2))
    b.step([[RIGHT2]])
    assert (b.x[0, 0], b.y[0, 0], b.bearing[0, 0]) == (8, 9, E)
    assert b.observe()[0, 0, 20:].tolist() == [0, 0, 0, 0, 0, 1, 0, 0]


# ----------------------------------------------------------------------------- masks
def test_masks_at_edges_and_corners():
    # (cell, target, first bearing, mask). Action a goes to bearing (b + a - 2) % 8.
    cases = [
        ((0, 7), (0, 0), N, [0, 0, 1, 1, 1]),  # W, NW off the left edge; N, NE, E fine
        ((15, 7), (15, 15), S, [0, 0, 1, 1, 1]),  # E, SE off the right edge
        ((7, 0), (15, 0), E, [0, 0, 1, 1, 1]),  # N, NE off the top
        ((7, 15), (0, 15), W, [0, 0, 1, 1, 1]),  # S, SW off the bottom
        ((0, 0), (5, 0), E, [0, 0, 1, 1, 1]),  # corner: N, NE out; E, SE, S in
        ((0, 0), (0, 5), S, [1, 1, 1, 0, 0]),  # corner: E, SE, S in; SW, W out
        ((15, 15), (15, 3), N, [1, 1, 1, 0, 0]),  # corner: W, NW, N in; NE, E out
        ((5, 5), (5, 0), N, [1, 1, 1, 1, 1]),  # inside: all five
    ]
    b = MNTBatch(MNTConfig(n_agents=1, n_mines=0), len(cases))
    b.reset_layout([[c[0]] for c in cases], [c[1] for c in cases], np.zeros((len(cases), 0, 2)))
    mask = b.action_mask()
    for f, (cell, _t, first, expected) in enumerate(cases):
        assert b.bearing[f, 0] == first, cell
        assert mask[f, 0].astype(int).tolist() == expected, cell


def test_stuck_agent_turns_180_before_it_is_observed():
    # (1, 1) facing N (target (1, 0)); turn left 45 to NW and move into the corner (0, 0). Facing
    # NW there, every action (SW, W, NW, N, NE) leaves the field: the agent turns to SE (3).
    b = one_field([(1, 1)], (1, 0))
    reward = b.step([[LEFT]])
    assert (b.x[0, 0], b.y[0, 0], b.bearing[0, 0]) == (0, 0, SE)
    assert b.status[0, 0] == A
    np.testing.assert_allclose(reward[0, 0], 1 / 2, rtol=1e-6)  # Chebyshev to (1, 0) is 1
    # SE: NE out, E in, SE in, S in, SW out.
    assert b.action_mask()[0, 0].astype(int).tolist() == [0, 1, 1, 1, 0]
    # SE slots NE, E, SE, S, SW: NE min(16, y + 1 = 1) = 1, E 16, SE 16, S 16, SW min(1, 16) = 1.
    # Target (1, 0): dx = +1, dy = 0 -> E (2); relative (8 + 2 - 3) % 8 = 7.
    check_obs(b.observe()[0, 0], [1, 16, 16, 16, 1], [1, 16, 16, 16, 1], 7)


def test_agent_timing_out_stuck_is_turned_too_and_feasible_mask():
    # As above with max_steps 1: the agent times out in the corner facing NW. Its next
    # observation is what a learner bootstraps from, so it is turned to SE as well. The
    # feasible mask ignores status (E, SE, S stay on the field); the action mask is empty.
    b = one_field([(1, 1)], (1, 0), max_steps=1)
    b.step([[LEFT]])
    assert (b.x[0, 0], b.y[0, 0], b.bearing[0, 0], b.status[0, 0]) == (0, 0, SE, TO)
    assert b.feasible_mask()[0, 0].astype(int).tolist() == [0, 1, 1, 1, 0]
    assert b.action_mask()[0, 0].astype(int).tolist() == [0, 0, 0, 0, 0]
    # An agent that ends on a mine (or collides) in the corner is not turned: it never acts again.
    b = one_field([(1, 1)], (1, 0), [(0, 0)])
    b.step([[LEFT]])
    assert (b.bearing[0, 0], b.status[0, 0]) == (NW, M)
    assert b.feasible_mask()[0, 0].tolist() == [False] * 5


# ----------------------------------------------------------------------------- rewards
def test_reward_target_mine_and_immediate():
    # Field 0: (5, 5) facing N, target (5, 4): moving ahead reaches it, reward 1.
    b = one_field([(5, 5)], (5, 4))
    assert b.step([[AHEAD]])[0, 0] == 1.0 and b.status[0, 0] == T
    # A mine at (5, 4) ahead (target (5, 0)): reward 0, outcome mine.
    b = one_field([(5, 5)], (5, 0), [(5, 4)])
    assert b.step([[AHEAD]])[0, 0] == 0.0 and b.status[0, 0] == M
    # Immediate: ahead to (5, 4), Chebyshev to (5, 0) is 4 -> 1/5; NE to (6, 4): max(1, 4) = 4
    # -> 1/5; E to (6, 5): max(1, 5) = 5 -> 1/6; W to (4, 5): 1/6; NW to (4, 4): 1/5.
    for action, expected in [(AHEAD, 1 / 5), (RIGHT, 1 / 5), (RIGHT2, 1 / 6), (LEFT2, 1 / 6), (LEFT, 1 / 5)]:
        b = one_field([(5, 5)], (5, 0))
        np.testing.assert_allclose(b.step([[action]])[0, 0], expected, rtol=1e-6)
        assert b.status[0, 0] == A


def test_reward_sparse_mode():
    b = one_field([(5, 5)], (5, 0), reward_mode="sparse")
    assert b.step([[AHEAD]])[0, 0] == 0.0  # not on the target: 0
    b = one_field([(5, 5)], (5, 4), reward_mode="sparse")
    assert b.step([[AHEAD]])[0, 0] == 1.0  # on the target: 1


def test_infeasible_action_turns_and_stays_with_its_cells_reward():
    # (0, 5) facing N (target (0, 0)); action 0 turns to W, which leaves the field: it stays at
    # (0, 5) facing W. Reward: Chebyshev (0, 5)-(0, 0) = 5 -> 1/6. Facing W at the left edge:
    # S in, SW out, W out, NW out, N in.
    b = one_field([(0, 5)], (0, 0))
    reward = b.step([[LEFT2]])
    assert (b.x[0, 0], b.y[0, 0], b.bearing[0, 0], b.status[0, 0]) == (0, 5, W, A)
    np.testing.assert_allclose(reward[0, 0], 1 / 6, rtol=1e-6)
    assert b.action_mask()[0, 0].astype(int).tolist() == [1, 0, 0, 0, 1]
    assert b.t[0] == 1


# ----------------------------------------------------------------------------- collisions
def test_two_agents_moving_into_one_cell_collide_and_stay_obstacles():
    # Target (5, 0). A (4, 6): dx +1, dy -6 -> NE -> first bearing N. B (6, 6): NW -> N.
    # C (5, 7): straight N. A turns right to NE -> (5, 5); B turns left to NW -> (5, 5): collision.
    # C moves ahead to (5, 6): reward 1 / (1 + 6).
    b = one_field([(4, 6), (6, 6), (5, 7)], (5, 0))
    assert b.bearing[0].tolist() == [N, N, N]
    reward = b.step([[RIGHT, LEFT, AHEAD]])
    assert b.status[0].tolist() == [C, C, A]
    assert reward[0, 0] == 0.0 and reward[0, 1] == 0.0
    np.testing.assert_allclose(reward[0, 2], 1 / 7, rtol=1e-6)
    assert b.pos[0].tolist() == [[5, 5], [5, 5], [5, 6]]
    # C at (5, 6) facing N sees the stopped agents right ahead: agent sonar ahead r = 1.
    obs_c = b.observe()[0, 2]
    assert obs_c[10 + 2] == 1.0 and obs_c[15 + 2] == 0.0
    # C walks into the stopped pair: it collides too. The stopped agents' actions are ignored.
    reward = b.step([[RIGHT2, RIGHT2, AHEAD]])
    assert b.status[0].tolist() == [C, C, C]
    assert reward[0].tolist() == [0.0, 0.0, 0.0]
    assert b.pos[0].tolist() == [[5, 5], [5, 5], [5, 5]]
    assert b.field_done[0]


def test_agent_staying_put_is_hit_by_one_moving_in():
    # A at (0, 5) facing N (target (0, 0)) turns W (infeasible): stays. B at (1, 6) facing N
    # (dx -1 -> NW -> N) turns left to NW -> (0, 5): both on (0, 5), both collide.
    b = one_field([(0, 5), (1, 6)], (0, 0))
    b.step([[LEFT2, LEFT]])
    assert b.status[0].tolist() == [C, C]


def test_agents_on_target_or_mine_are_not_obstacles():
    # Target (5, 3), mine (8, 5). All first bearings N (dx <= 0 < -dy or straight north).
    # Step 1: A (5, 4) -> (5, 3) target; B (6, 5) -> (6, 4); C (8, 6) -> (8, 5) mine; D (9, 7) -> (9, 6).
    b = one_field([(5, 4), (6, 5), (8, 6), (9, 7)], (5, 3), [(8, 5)])
    assert b.bearing[0].tolist() == [N, N, N, N]
    reward = b.step([[AHEAD] * 4])
    assert b.status[0].tolist() == [T, A, M, A]
    # B at (6, 4): Chebyshev to (5, 3) = 1 -> 1/2. D at (9, 6): max(4, 3) = 4 -> 1/5.
    np.testing.assert_allclose(reward[0], [1.0, 1 / 2, 0.0, 1 / 5], rtol=1e-6)
    obs = b.observe()[0]
    # B facing N: the NW slot (1) would see A at (5, 3), r = 1, if A were an obstacle; A left the
    # field, so it is the wall: min(x + 1, y + 1) = min(7, 5) = 5.
    np.testing.assert_allclose(obs[1, 10 + 1], 1 / 5, rtol=1e-6)
    # D facing N: NW slot. The mine at (8, 5) is r = 1 for mine sonar; C (dead on it) is not an
    # agent obstacle: agent sonar is the wall, min(9 + 1, 6 + 1) = 7.
    assert obs[3, 1] == 1.0
    np.testing.assert_allclose(obs[3, 10 + 1], 1 / 7, rtol=1e-6)
    # Step 2: B turns left to NW -> (5, 3): target (not a collision with A). D turns left to
    # NW -> (8, 5): the mine (not a collision with C).
    reward = b.step([[AHEAD, LEFT, AHEAD, LEFT]])
    assert b.status[0].tolist() == [T, T, M, M]
    assert reward[0].tolist() == [0.0, 1.0, 0.0, 0.0]
    assert b.field_done[0]


def test_several_agents_reach_the_target_on_one_step():
    # Target (5, 4). A (4, 5): NE -> N, turns right to NE -> (5, 4). B (6, 5): NW -> N, turns
    # left to NW -> (5, 4). Both reach it: reward 1 each, no collision.
    b = one_field([(4, 5), (6, 5)], (5, 4))
    reward = b.step([[RIGHT, LEFT]])
    assert b.status[0].tolist() == [T, T]
    assert reward[0].tolist() == [1.0, 1.0]
    assert b.field_done[0]


# ----------------------------------------------------------------------------- time-out
def test_timeout_after_30_steps():
    # (0, 8) facing N (target (0, 0)); action 0 turns W and stays (infeasible), then ahead (W)
    # stays too. Active through step 29, timed out on step 30 (reward still paid: 1 / (1 + 8)).
    b = one_field([(0, 8)], (0, 0))
    b.step([[LEFT2]])
    for _ in range(28):
        b.step([[AHEAD]])
    assert b.t[0] == 29 and b.status[0, 0] == A
    reward = b.step([[AHEAD]])
    assert b.t[0] == 30 and b.status[0, 0] == TO
    np.testing.assert_allclose(reward[0, 0], 1 / 9, rtol=1e-6)
    assert b.field_done[0]
    # Done: further steps change nothing and pay nothing.
    assert b.step([[AHEAD]])[0, 0] == 0.0 and b.t[0] == 30 and b.status[0, 0] == TO


def test_target_on_step_30_counts_as_target():
    # (0, 15) facing N, target (0, 14). Step 1 turns W (stays), steps 2..29 keep facing W
    # (stays), step 30 turns +90 to N and reaches the target.
    b = one_field([(0, 15)], (0, 14))
    b.step([[LEFT2]])
    for _ in range(28):
        b.step([[AHEAD]])
    assert b.t[0] == 29 and b.status[0, 0] == A
    assert b.step([[RIGHT2]])[0, 0] == 1.0
    assert b.t[0] == 30 and b.status[0, 0] == T


def test_collision_on_the_last_step_counts_as_collision():
    # max_steps 1: the pair of test_agent_staying_put_is_hit_by_one_moving_in collides on step 1.
    b = one_field([(0, 5), (1, 6)], (0, 0), max_steps=1)
    b.step([[LEFT2, LEFT]])
    assert b.status[0].tolist() == [C, C]


# ----------------------------------------------------------------------------- layouts
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_layout_invariants_over_many_seeds(scenario):
    cfg = scenario_config(scenario)
    n, m, r = cfg.n_agents, cfg.n_mines, 500
    b = MNTBatch(cfg, r)
    for episode in (0, 1, 7):
        b.reset(np.arange(r) * 7919 + 3, episode)
        cells = np.concatenate([b.pos, b.target[:, None], b.mines], axis=1)  # (R, n + 1 + m, 2)
        assert cells.shape == (r, n + 1 + m, 2)
        assert ((cells >= 0) & (cells < 16)).all()
        flat = cells[..., 1] * 16 + cells[..., 0]
        assert all(len(set(row)) == n + 1 + m for row in flat.tolist())  # all distinct
        # First bearing: target above (dy < 0) -> N, below -> S, level -> E or W (docs/spec.md section 1).
        dx = b.target[:, None, 0] - b.x
        dy = b.target[:, None, 1] - b.y
        expected = np.where(dy < 0, N, np.where(dy > 0, S, np.where(dx > 0, E, W)))
        np.testing.assert_array_equal(b.bearing, expected)
        assert (b.status == A).all() and (b.t == 0).all()
        assert b.action_mask().any(-1).all()  # N/S/E/W always leaves a feasible action
        assert len(set(flat[:, n].tolist())) > 150  # targets spread over the field


def test_layout_is_the_keyed_random_permutation():
    # docs/spec.md section 4 / keyed_random: a layout is the first n + 1 + m cells (cell = y * 16 + x)
    # of the permutation that sorts the 256 layout keys of (seed, episode).
    cfg = scenario_config("5a10m")
    b = MNTBatch(cfg, 3)
    seeds = [0, 12345, 2**40 + 1]
    b.reset(seeds, 4)
    for f, seed in enumerate(seeds):
        bits = random_bits(seed, FIELD, 4, 0, Purpose.LAYOUT, 256)
        cells = np.argsort(bits)[: 5 + 1 + 10]
        xy = np.stack([cells % 16, cells // 16], axis=-1)
        assert b.pos[f].tolist() == xy[:5].tolist()
        assert b.target[f].tolist() == xy[5].tolist()
        assert b.mines[f].tolist() == xy[6:].tolist()


def test_layout_depends_on_seed_and_episode_only():
    cfg = scenario_config("3a5m")
    together = MNTBatch(cfg, 4)
    together.reset([5, 6, 7, 8], 3)
    for f, seed in enumerate([5, 6, 7, 8]):
        alone = MNTBatch(cfg, 1)
        alone.reset([seed], 3)
        assert alone.pos[0].tolist() == together.pos[f].tolist()
        assert alone.target[0].tolist() == together.target[f].tolist()
        assert alone.mines[0].tolist() == together.mines[f].tolist()
    other = MNTBatch(cfg, 4)
    other.reset([5, 6, 7, 8], 4)
    assert other.pos.tolist() != together.pos.tolist()  # another episode, other layouts


def _random_episode(cfg, seeds, episode, rng_seed):
    b = MNTBatch(cfg, len(seeds))
    b.reset(seeds, episode)
    rng = np.random.default_rng(rng_seed)
    trace = []
    while not b.field_done.all():
        obs, mask = b.observe(), b.action_mask()
        actions = rng.integers(0, 5, size=mask.shape[:2])
        reward = b.step(actions)
        trace.append((obs, mask, actions, reward, b.status.copy(), b.pos))
    return trace


def test_same_seed_gives_the_same_episodes():
    cfg = scenario_config("5a10m")
    first = _random_episode(cfg, [1, 2, 3], 9, rng_seed=0)
    again = _random_episode(cfg, [1, 2, 3], 9, rng_seed=0)
    assert len(first) == len(again) > 0
    for a, b in zip(first, again):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


# ----------------------------------------------------------------------------- reference check
DIRS = [(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)]


def _sign_bearing(dx, dy):
    sx, sy = (dx > 0) - (dx < 0), (dy > 0) - (dy < 0)
    return {(0, -1): 0, (1, -1): 1, (1, 0): 2, (1, 1): 3, (0, 1): 4, (-1, 1): 5, (-1, 0): 6, (-1, -1): 7,
            (0, 0): 0}[(sx, sy)]


class Reference:
    """docs/spec.md section 1, one agent at a time in plain Python: the oracle for random episodes."""

    def __init__(self, cfg, agents, target, mines):
        self.cfg, self.size = cfg, cfg.size
        self.pos = [list(p) for p in agents]
        self.target, self.mines = tuple(target), {tuple(m) for m in mines}
        snap = {0: 0, 1: 0, 7: 0, 2: 2, 6: 6, 3: 4, 4: 4, 5: 4}
        self.bearing = [snap[_sign_bearing(target[0] - x, target[1] - y)] for x, y in agents]
        self.status = [A] * len(agents)
        self.t = 0

    def _inside(self, x, y):
        return 0 <= x < self.size and 0 <= y < self.size

    def feasible(self, i):
        x, y = self.pos[i]
        out = []
        for a in range(5):
            dx, dy = DIRS[(self.bearing[i] + a - 2) % 8]
            out.append(self.status[i] == A and self._inside(x + dx, y + dy))
        return out

    def _ray(self, i, direction, blocked):
        x, y = self.pos[i]
        dx, dy = DIRS[direction]
        r = 1
        while self._inside(x + r * dx, y + r * dy) and (x + r * dx, y + r * dy) not in blocked:
            r += 1
        return np.float32(1.0) / np.float32(r)

    def observe(self, i):
        slots = [(self.bearing[i] + 6 + k) % 8 for k in range(5)]
        mine = [self._ray(i, d, self.mines) for d in slots]
        parts = mine + [np.float32(1) - s for s in mine]
        if self.cfg.agent_sonar:
            standing = {tuple(p) for j, p in enumerate(self.pos) if j != i and self.status[j] in (A, C)}
            agent = [self._ray(i, d, standing) for d in slots]
            parts += agent + [np.float32(1) - s for s in agent]
        tb = _sign_bearing(self.target[0] - self.pos[i][0], self.target[1] - self.pos[i][1])
        onehot = [0.0] * 8
        onehot[(8 + tb - self.bearing[i]) % 8] = 1.0
        return np.array(parts + onehot, dtype=np.float32)

    def step(self, actions):
        was_active = [s == A for s in self.status]
        for i, a in enumerate(actions):
            if was_active[i]:
                self.bearing[i] = (self.bearing[i] + a - 2) % 8
                dx, dy = DIRS[self.bearing[i]]
                x, y = self.pos[i]
                if self._inside(x + dx, y + dy):
                    self.pos[i] = [x + dx, y + dy]
        if any(was_active):
            self.t += 1
        reward = [0.0] * len(actions)
        new = list(self.status)
        for i in range(len(actions)):
            if not was_active[i]:
                continue
            cell = tuple(self.pos[i])
            if cell == self.target:
                new[i], reward[i] = T, 1.0
            elif cell in self.mines:
                new[i] = M
        still = [was_active[i] and new[i] == A for i in range(len(actions))]
        for i in range(len(actions)):
            if still[i]:
                others = [j for j in range(len(actions)) if j != i and (still[j] or self.status[j] == C)]
                if any(self.pos[j] == self.pos[i] for j in others):
                    new[i] = C
                else:
                    cheb = max(abs(self.target[0] - self.pos[i][0]), abs(self.target[1] - self.pos[i][1]))
                    if self.cfg.reward_mode == "immediate":
                        reward[i] = float(np.float32(1) / (np.float32(1) + np.float32(cheb)))
                    if self.t >= self.cfg.max_steps:
                        new[i] = TO
        self.status = new
        for i in range(len(actions)):  # stuck: active ones, and ones that time out now, turn 180
            x, y = self.pos[i]
            moves = [self._inside(x + DIRS[(self.bearing[i] + a - 2) % 8][0], y + DIRS[(self.bearing[i] + a - 2) % 8][1])
                     for a in range(5)]
            if was_active[i] and self.status[i] in (A, TO) and not any(moves):
                self.bearing[i] = (self.bearing[i] + 4) % 8
        return reward


@pytest.mark.parametrize(
    "scenario, overrides",
    [("3a5m", {}), ("15a3m", {"size": 6}), ("10a5m", {"agent_sonar": False, "size": 8}),
     ("5a10m", {"reward_mode": "sparse", "size": 7, "max_steps": 12})],
)
@pytest.mark.parametrize("compiled", [False, True], ids=["numpy", "compiled"])
def test_core_matches_a_plain_python_reference(scenario, overrides, compiled):
    cfg = scenario_config(scenario, **overrides)
    rng = np.random.default_rng(11)
    r, n = 8, cfg.n_agents
    b = MNTBatch(cfg, r, compiled=compiled)
    assert (b._c is not None) == (compiled and kernel.step_module() is not None)
    for episode in range(2):
        b.reset(np.arange(r) + 100, episode)
        refs = [Reference(cfg, b.pos[f].tolist(), b.target[f].tolist(), b.mines[f].tolist()) for f in range(r)]
        while True:
            assert b.status.tolist() == [ref.status for ref in refs]
            assert b.pos.tolist() == [ref.pos for ref in refs]
            assert b.bearing.tolist() == [ref.bearing for ref in refs]
            assert b.action_mask().tolist() == [[ref.feasible(i) for i in range(n)] for ref in refs]
            expected = np.array([[ref.observe(i) for i in range(n)] for ref in refs])
            np.testing.assert_allclose(b.observe(), expected, rtol=0, atol=1e-7)
            if b.field_done.all():
                break
            # Half feasible choices, half anything in 0..4 (infeasible ones turn and stay).
            mask = b.action_mask()
            random_any = rng.integers(0, 5, size=(r, n))
            feasible_pick = (rng.random(mask.shape) * mask).argmax(-1)
            actions = np.where(rng.random((r, n)) < 0.5, random_any, feasible_pick)
            reward = b.step(actions)
            expected = [ref.step(actions[f].tolist()) for f, ref in enumerate(refs)]
            np.testing.assert_allclose(reward, expected, rtol=0, atol=1e-7)
            assert b.t.tolist() == [ref.t for ref in refs]


@pytest.mark.parametrize(
    "scenario, overrides",
    [("3a5m", {}), ("15a3m", {}), ("10a5m", {"agent_sonar": False}), ("5a10m", {"collision": "terminal"}),
     ("3a5m", {"reward_mode": "immediate", "size": 5, "max_steps": 9})],
)
def test_compiled_step_equals_the_numpy_step(scenario, overrides):
    """The compiled step and observation (agent_node/_kernel_mnt.h) against the numpy ones, bit for bit: every
    array of the state, the rewards, observations and masks after every step of 40 fields' episodes."""
    if kernel.step_module() is None:
        pytest.skip("the compiled step is not in use here")
    cfg = scenario_config(scenario, **overrides)
    r = 40
    fields = {c: MNTBatch(cfg, r, compiled=c) for c in (True, False)}
    rng = np.random.default_rng(5)
    for episode in range(3):
        for b in fields.values():
            b.reset(np.arange(r), episode)
        while True:
            views = {c: (b.observe(), b.feasible_mask(), b.action_mask(), *b.sense(), b.status.copy(), b.t.copy(),
                         b._s.copy(), b._stopped.copy(), b._any_active.copy(), b._codes.copy(), b.pos)
                     for c, b in fields.items()}
            assert views[True][5].tobytes() == views[True][2].tobytes()  # sense's action mask is action_mask's
            for x, y in zip(views[True], views[False]):
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
            if fields[True].field_done.all():
                break
            mask = fields[True].action_mask()
            actions = np.where(rng.random((r, cfg.n_agents)) < 0.3, rng.integers(0, 5, (r, cfg.n_agents)),
                               (rng.random(mask.shape) * mask).argmax(-1))
            rewards = [b.step(actions) for b in fields.values()]
            assert rewards[0].dtype == rewards[1].dtype and rewards[0].tobytes() == rewards[1].tobytes()


# ----------------------------------------------------------------------------- bad input
def test_bad_actions():
    b = one_field([(5, 5), (9, 9)], (0, 0))
    with pytest.raises(ValueError, match="shape"):
        b.step([[2]])
    with pytest.raises(TypeError, match="integers"):
        b.step([[2.0, 1.0]])
    with pytest.raises(ValueError, match="action 5 is outside 0..4"):
        b.step([[5, 1]])
    with pytest.raises(ValueError, match="action -1 is outside 0..4"):
        b.step([[2, -1]])
    assert b.t[0] == 0  # nothing happened
    b.step(np.array([[2, 2]], dtype=np.uint8))  # any integer dtype


def test_done_agents_ignore_their_action_entries():
    # A reaches the target (5, 4) on step 1; then its entry may be anything.
    b = one_field([(5, 5), (9, 9)], (5, 4))
    b.step([[AHEAD, AHEAD]])
    assert b.status[0].tolist() == [T, A]
    b.step([[99, AHEAD]])
    assert b.status[0].tolist() == [T, A] and b.pos[0, 0].tolist() == [5, 4]


@pytest.mark.parametrize(
    "agents, target, mines, message",
    [
        ([(16, 0)], (0, 0), [(3, 3)], "outside the 16x16 field"),
        ([(0, -1)], (0, 0), [(3, 3)], "outside"),
        ([(1, 1)], (1, 1), [(3, 3)], r"two objects .* on cell \[1, 1\]"),
        ([(1, 1)], (2, 2), [(2, 2)], r"two objects .* on cell \[2, 2\]"),  # a mine on the target
        ([(1, 1), (2, 1)], (5, 5), [(3, 3)], "layout has 2 agents, the scenario needs 1"),
        ([(1, 1)], (5, 5), [], "layout has 0 mines, the scenario needs 1"),
        ([(1.5, 1)], (5, 5), [(3, 3)], "integer"),
        ([(1, 1, 1)], (5, 5), [(3, 3)], "integer"),
        ([(1, 1)], (5, 5, 5), [(3, 3)], "integer"),
        ([(1, 1)], [(5, 5), (6, 6)], [(3, 3)], "one"),
        ([(1, 1)], "a", [(3, 3)], "integer"),
    ],
)
def test_bad_layouts(agents, target, mines, message):
    b = MNTBatch(MNTConfig(n_agents=1, n_mines=1), 1)
    with pytest.raises(ValueError, match=message):
        b.reset_layout([agents], target, [mines])


def test_two_agents_on_one_cell_is_a_bad_layout():
    b = MNTBatch(MNTConfig(n_agents=2, n_mines=0), 1)
    with pytest.raises(ValueError, match=r"two objects .* on cell \[4, 2\]"):
        b.reset_layout([[(4, 2), (4, 2)]], [(0, 0)], [[]])


def test_bad_configs():
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        scenario_config("nope")
    with pytest.raises(ValueError, match="unknown override.*name"):
        scenario_config("3a5m", name="mine")
    with pytest.raises(ValueError, match="--collision must be one of terminal, reference"):
        scenario_config("3a5m", collision="soft")
    with pytest.raises(ValueError, match="unknown override.*colour"):
        scenario_config("3a5m", colour="red")
    with pytest.raises(TypeError, match="size must be an integer"):
        scenario_config("3a5m", size="16")
    with pytest.raises(TypeError, match="agent_sonar must be True or False"):
        scenario_config("3a5m", agent_sonar="yes")
    with pytest.raises(ValueError, match="--reward-mode must be one of"):
        scenario_config("3a5m", reward_mode="dense")
    with pytest.raises(ValueError, match="do not fit"):
        scenario_config("15a3m", size=4)
    with pytest.raises(ValueError, match="n_fields"):
        MNTBatch(scenario_config("3a5m"), 0)
    with pytest.raises(ValueError, match="field size 254 is above 253"):
        MNTBatch(scenario_config("3a5m", size=254), 1)


def test_scenarios_and_overrides():
    assert [(SCENARIOS[s].n_agents, SCENARIOS[s].n_mines) for s in ("3a5m", "5a10m", "10a5m", "15a3m")] == [
        (3, 5), (5, 10), (10, 5), (15, 3)]
    cfg = scenario_config("5a10m", size=10, n_mines=2, max_steps=7, agent_sonar=False, reward_mode="sparse")
    assert (cfg.n_agents, cfg.n_mines, cfg.size, cfg.max_steps, cfg.agent_sonar, cfg.reward_mode) == (
        5, 2, 10, 7, False, "sparse")
    assert cfg.obs_dim == 18 and scenario_config("3a5m").obs_dim == 28
    b = MNTBatch(cfg, 2)
    b.reset([0, 1], 0)
    assert b.observe().shape == (2, 5, 18) and b.observe().dtype == np.float32
    assert OUTCOME_NAMES == ("active", "target", "mine", "collision", "timeout")


def test_layout_draw_falls_back_to_64_bit_keys_on_ties(monkeypatch):
    # Keys whose upper 32 bits all tie: the fast path cannot pick the k smallest, the exact
    # path must, and give argsort order on the full keys (here: cell c has key 1000 - c).
    import env_server.mnt_core as core

    def tied_bits(seeds, agent, episode, step, purpose, count):
        low = (1000 - np.arange(count)).astype(np.uint64)
        return np.broadcast_to((np.uint64(7) << np.uint64(32)) | low, (len(seeds), count)).copy()

    monkeypatch.setattr(core, "random_bits", tied_bits)
    cells = core._layout_cells(np.arange(3), 0, 16, 9)
    assert cells.tolist() == [list(range(255, 246, -1))] * 3


def test_big_batches_observe_like_single_fields():
    # 15a3m at R = 250 observes in chunks of fields; every field must read as if alone.
    cfg = scenario_config("15a3m")
    big = MNTBatch(cfg, 250)
    assert big._chunk < 250  # the chunked path
    seeds = np.arange(250) * 3 + 1
    big.reset(seeds, 2)
    actions = np.random.default_rng(5).integers(0, 5, size=(250, 15))
    big.step(actions)
    obs, mask, status = big.observe(), big.action_mask(), big.status
    for f in (0, 101, 249):
        alone = MNTBatch(cfg, 1)
        alone.reset([seeds[f]], 2)
        alone.step(actions[f : f + 1])
        np.testing.assert_array_equal(alone.observe()[0], obs[f])
        np.testing.assert_array_equal(alone.action_mask()[0], mask[f])
        assert alone.status[0].tolist() == status[f].tolist()
