"""The PettingZoo ParallelEnv over one MNT field: API contract, seeds, layouts, agreement with the core."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import parallel_api_test

from env_server.mnt import MNTParallelEnv, parallel_env
from env_server.mnt_core import OUTCOME_NAMES, MNTBatch, scenario_config

N, NE, E, SE, S, SW, W, NW = range(8)
LEFT2, LEFT, AHEAD, RIGHT, RIGHT2 = range(5)


@pytest.mark.parametrize("scenario, overrides", [("3a5m", {}), ("15a3m", {}), ("5a10m", {"agent_sonar": False})])
def test_parallel_api_test(scenario, overrides):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test warns about missing/extra entries
        parallel_api_test(parallel_env(scenario, **overrides), num_cycles=100)


def test_agents_and_spaces():
    env = parallel_env("5a10m")
    assert env.possible_agents == [f"agent_{i}" for i in range(5)]
    for name in env.possible_agents:
        obs_space, act_space = env.observation_space(name), env.action_space(name)
        assert obs_space == spaces.Box(0.0, 1.0, (28,), np.float32)
        assert act_space == spaces.Discrete(5)
    assert parallel_env("3a5m", agent_sonar=False).observation_space("agent_0").shape == (18,)
    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents
    for name in env.agents:
        assert obs[name].shape == (28,) and obs[name].dtype == np.float32
        assert env.observation_space(name).contains(obs[name])
        mask = infos[name]["action_mask"]
        assert mask.dtype == np.int8 and mask.shape == (5,) and set(mask.tolist()) <= {0, 1}
        assert infos[name]["outcome"] == "active"


def test_seed_names_the_episode_key():
    env = parallel_env("3a5m")
    core = MNTBatch(scenario_config("3a5m"), 1)
    env.reset(seed=42)
    for episode in range(3):
        core.reset([42], episode)
        assert env.batch.pos.tolist() == core.pos.tolist(), episode
        assert env.batch.target.tolist() == core.target.tolist()
        assert env.batch.mines.tolist() == core.mines.tolist()
        assert (env.episode_seed, env.episode) == (42, episode)
        env.reset()  # the next episode of seed 42
    env.reset(seed=42, options={"episode": 7})
    core.reset([42], 7)
    assert env.batch.pos.tolist() == core.pos.tolist() and env.episode == 7
    env.reset()
    core.reset([42], 8)
    assert env.batch.pos.tolist() == core.pos.tolist() and env.episode == 8
    env.reset(seed=42)  # a seed restarts the count
    core.reset([42], 0)
    assert env.batch.pos.tolist() == core.pos.tolist() and env.episode == 0


def test_reset_without_any_seed_picks_one():
    env = parallel_env("3a5m")
    env.reset()
    assert isinstance(env.episode_seed, int) and env.episode == 0
    layout = env.batch.pos.tolist()
    again = parallel_env("3a5m")
    again.reset(seed=env.episode_seed)
    assert again.batch.pos.tolist() == layout


def test_layout_option_places_the_layout():
    # agent_0 at (3, 5) with the target (3, 0) straight north: bearing N; agent_1 at (3, 9) is
    # also straight south of... no: target north of it too -> N. Mines (1, 5) and (3, 3).
    # agent_0 facing N: slots W, NW, N, NE, E. Mine sonar: W mine (1, 5) at r = 2; NW wall
    # min(4, 6) = 4; N mine (3, 3) at r = 2; NE wall min(13, 6) = 6; E wall 13.
    # Agent sonar: agent_1 is behind (S), so the walls: W 4, NW 4, N 6, NE 6, E 13.
    env = parallel_env("3a5m", n_mines=2)
    layout = {"agents": [[3, 5], [3, 9], [10, 10]], "target": [3, 0], "mines": [[1, 5], [3, 3]]}
    obs, infos = env.reset(seed=1, options={"layout": layout})
    assert env.batch.pos[0].tolist() == layout["agents"]
    assert env.batch.bearing[0].tolist() == [N, N, N]  # (10, 10) -> (3, 0): NW -> N
    r_mine, r_agent = np.array([2, 4, 2, 6, 13], np.float32), np.array([4, 4, 6, 6, 13], np.float32)
    expected = np.concatenate([1 / r_mine, 1 - 1 / r_mine, 1 / r_agent, 1 - 1 / r_agent, np.eye(8)[0]])
    np.testing.assert_allclose(obs["agent_0"], expected, rtol=0, atol=1e-7)
    # agent_1 at (3, 9) facing N sees agent_0 ahead at r = 4 (agent sonar N slot).
    np.testing.assert_allclose(obs["agent_1"][10 + 2], 1 / 4, rtol=1e-6)
    # A layout uses up an episode number: the next reset draws episode 1 of seed 1.
    assert env.episode == 0
    env.reset()
    core = MNTBatch(env.config, 1)
    core.reset([1], 1)
    assert env.batch.pos.tolist() == core.pos.tolist()


def test_terminations_truncations_and_outcomes():
    # agent_0 (5, 5) facing N reaches the target (5, 4); agent_1 (9, 9) steps on the mine
    # (9, 8)... first bearing of (9, 9) -> (5, 4): NW -> N, so ahead is (9, 8). agent_2 (0, 15)
    # turns W into the edge and stays: with max_steps 2 it times out on step 2.
    env = parallel_env("3a5m", n_mines=1, max_steps=2)
    layout = {"agents": [[5, 5], [9, 9], [0, 15]], "target": [5, 4], "mines": [[9, 8]]}
    env.reset(seed=0, options={"layout": layout})
    obs, rew, term, trunc, infos = env.step({"agent_0": AHEAD, "agent_1": AHEAD, "agent_2": LEFT2})
    assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == {"agent_0", "agent_1", "agent_2"}
    assert rew["agent_0"] == 1.0 and rew["agent_1"] == 0.0
    # agent_2 stays at (0, 15), off the target: the sparse reward (the default) pays 0 there
    assert rew["agent_2"] == 0.0
    # with the immediate reward: Chebyshev to (5, 4) = max(5, 11) = 11 -> 1/12
    env = parallel_env("3a5m", n_mines=1, max_steps=2, reward_mode="immediate")
    env.reset(seed=0, options={"layout": layout})
    assert env.step({"agent_0": AHEAD, "agent_1": AHEAD, "agent_2": LEFT2})[1]["agent_2"] == pytest.approx(1 / 12,
                                                                                                       rel=1e-6)
    assert (term["agent_0"], trunc["agent_0"], infos["agent_0"]["outcome"]) == (True, False, "target")
    assert (term["agent_1"], trunc["agent_1"], infos["agent_1"]["outcome"]) == (True, False, "mine")
    assert (term["agent_2"], trunc["agent_2"], infos["agent_2"]["outcome"]) == (False, False, "active")
    assert infos["agent_0"]["action_mask"].tolist() == [0, 0, 0, 0, 0]  # done: nothing feasible
    assert env.agents == ["agent_2"]
    obs, rew, term, trunc, infos = env.step({"agent_2": AHEAD})
    assert set(obs) == {"agent_2"}
    assert (term["agent_2"], trunc["agent_2"], infos["agent_2"]["outcome"]) == (False, True, "timeout")
    assert env.agents == []


def test_collision_is_a_termination():
    # (0, 5) stays (turns W into the edge), (1, 6) moves NW onto it: both collide.
    env = parallel_env("3a5m", n_mines=0)
    env.reset(seed=0, options={"layout": {"agents": [[0, 5], [1, 6], [9, 9]], "target": [0, 0], "mines": []}})
    _, rew, term, trunc, infos = env.step({"agent_0": LEFT2, "agent_1": LEFT, "agent_2": AHEAD})
    assert [infos[a]["outcome"] for a in ("agent_0", "agent_1")] == ["collision", "collision"]
    assert term["agent_0"] and term["agent_1"] and not trunc["agent_0"]
    assert rew["agent_0"] == 0.0 and rew["agent_1"] == 0.0
    assert env.agents == ["agent_2"]


@pytest.mark.parametrize("scenario, overrides", [("3a5m", {}), ("10a5m", {"size": 8}), ("5a10m", {"agent_sonar": False})])
def test_env_and_core_agree_step_for_step(scenario, overrides):
    cfg = scenario_config(scenario, **overrides)
    r, seed0 = 6, 50
    core = MNTBatch(cfg, r)
    envs = [MNTParallelEnv(cfg) for _ in range(r)]
    rng = np.random.default_rng(0)
    for episode in range(3):
        core.reset(seed0 + np.arange(r), episode)
        env_out = [env.reset(seed=seed0 + f, options={"episode": episode}) for f, env in enumerate(envs)]
        obs, mask = core.observe(), core.action_mask()
        for f, (o, info) in enumerate(env_out):
            for i, name in enumerate(envs[f].possible_agents):
                np.testing.assert_array_equal(o[name], obs[f, i])
                np.testing.assert_array_equal(info[name]["action_mask"], mask[f, i])
        while not core.field_done.all():
            actions = rng.integers(0, 5, size=(r, cfg.n_agents))  # infeasible ones included
            was_active = core.active.copy()
            reward = core.step(actions)
            obs, mask = core.observe(), core.action_mask()
            for f, env in enumerate(envs):
                live = [name for i, name in enumerate(env.possible_agents) if was_active[f, i]]
                assert env.agents == live
                if not live:
                    continue
                o, rew, term, trunc, info = env.step({name: int(actions[f, env.agent_name_mapping[name]]) for name in live})
                for name in live:
                    i = env.agent_name_mapping[name]
                    np.testing.assert_array_equal(o[name], obs[f, i])
                    assert rew[name] == reward[f, i]
                    status = OUTCOME_NAMES[core.status[f, i]]
                    assert info[name]["outcome"] == status
                    assert term[name] == (status in ("target", "mine", "collision"))
                    assert trunc[name] == (status == "timeout")
                    np.testing.assert_array_equal(info[name]["action_mask"], mask[f, i])
            for f, env in enumerate(envs):
                assert env.batch.pos.tolist() == core.pos[f : f + 1].tolist()
                assert env.batch.bearing.tolist() == core.bearing[f : f + 1].tolist()
        assert all(not env.agents for env in envs)


# ----------------------------------------------------------------------------- bad input
def _fresh():
    env = parallel_env("3a5m")
    env.reset(seed=0)
    return env


@pytest.mark.parametrize(
    "value, error, message",
    [
        (5, ValueError, "action for agent_0 is 5, outside 0..4"),
        (-1, ValueError, "outside 0..4"),
        (2.0, TypeError, "action for agent_0 must be an integer in 0..4, got float"),
        ("2", TypeError, "got str"),
        (None, TypeError, "got NoneType"),
        (np.array([2]), TypeError, "got ndarray"),
        (np.array(2), TypeError, "got ndarray"),
        (True, TypeError, "got bool"),
    ],
)
def test_bad_action_values(value, error, message):
    env = _fresh()
    with pytest.raises(error, match=message):
        env.step({"agent_0": value, "agent_1": 2, "agent_2": 2})
    env.step({"agent_0": np.int64(2), "agent_1": 2, "agent_2": np.uint8(2)})  # the env still works


def test_bad_action_names():
    env = _fresh()
    with pytest.raises(ValueError, match="unknown agent.*'agent_9'"):
        env.step({"agent_0": 2, "agent_1": 2, "agent_2": 2, "agent_9": 2})
    with pytest.raises(ValueError, match="no action for active agent.*agent_2"):
        env.step({"agent_0": 2, "agent_1": 2})
    with pytest.raises(TypeError, match="dict"):
        env.step([2, 2, 2])
    # agent_0 reaches the target; an action for it afterwards is an error.
    env.reset(seed=0, options={"layout": {"agents": [[5, 5], [9, 9], [12, 12]], "target": [5, 4],
                                          "mines": [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4]]}})
    env.step({"agent_0": AHEAD, "agent_1": AHEAD, "agent_2": AHEAD})
    assert env.agents == ["agent_1", "agent_2"]
    with pytest.raises(ValueError, match="done this episode: agent_0"):
        env.step({"agent_0": 2, "agent_1": 2, "agent_2": 2})
    env.step({"agent_1": 2, "agent_2": 2})


def test_step_before_reset_and_after_the_end():
    env = parallel_env("3a5m")
    with pytest.raises(RuntimeError, match="before reset"):
        env.step({})
    env = parallel_env("3a5m", max_steps=1)
    env.reset(seed=0)
    env.step({name: 2 for name in env.agents})
    assert env.agents == []
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step({})


def test_bad_reset_arguments_and_overrides():
    env = parallel_env("3a5m")
    with pytest.raises(ValueError, match="seed must be a 64-bit integer"):
        env.reset(seed=1.5)
    with pytest.raises(ValueError, match="episode"):
        env.reset(seed=1, options={"episode": -1})
    with pytest.raises(ValueError, match="exactly the keys agents, target, mines"):
        env.reset(seed=1, options={"layout": {"agents": [[0, 0]]}})
    with pytest.raises(ValueError, match="layout has 2 agents"):
        env.reset(seed=1, options={"layout": {"agents": [[0, 0], [1, 1]], "target": [5, 5],
                                              "mines": [[2, 2], [3, 3], [4, 4], [6, 6], [7, 7]]}})
    with pytest.raises(ValueError, match=r"two objects .* on cell \[5, 5\]"):
        env.reset(seed=1, options={"layout": {"agents": [[0, 0], [1, 1], [9, 9]], "target": [5, 5],
                                              "mines": [[5, 5], [3, 3], [4, 4], [6, 6], [7, 7]]}})
    with pytest.raises(ValueError, match="outside the 16x16 field"):
        env.reset(seed=1, options={"layout": {"agents": [[0, 0], [1, 1], [16, 9]], "target": [5, 5],
                                              "mines": [[2, 2], [3, 3], [4, 4], [6, 6], [7, 7]]}})
    with pytest.raises(ValueError, match="unknown override.*speed"):
        parallel_env("3a5m", speed=2)
    with pytest.raises(ValueError, match="unknown scenario"):
        parallel_env("4a4m")
    with pytest.raises(ValueError, match="unknown agent"):
        env.observation_space("agent_7")
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env("3a5m", render_mode="video")


# ----------------------------------------------------------------------------- render, CLI
def test_render_text_and_rgb():
    env = parallel_env("3a5m", render_mode="ansi")
    env.reset(seed=0, options={"layout": {"agents": [[0, 5], [1, 6], [9, 9]], "target": [0, 0],
                                          "mines": [[3, 3], [4, 4], [5, 5], [6, 6], [7, 7]]}})
    text = env.render()
    rows = text.splitlines()
    grid = {int(line[:3]): line[4:] for line in rows if line[:3].strip().isdigit() and len(line) > 4}
    assert grid[0][0] == "T" and grid[3][6] == "*"
    assert grid[5][:2] == "0↑" and grid[6][2:4] == "1↑" and grid[9][18:20] == "2↑"
    env.step({"agent_0": LEFT2, "agent_1": LEFT, "agent_2": AHEAD})  # 0 and 1 collide on (0, 5)
    grid = {int(line[:3]): line[4:] for line in env.render().splitlines() if line[:3].strip().isdigit() and len(line) > 4}
    assert grid[5][:2] == "0X"
    assert "collision" in env.render()
    picture = parallel_env("3a5m", render_mode="rgb_array")
    picture.reset(seed=0)
    image = picture.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3 and image.shape[0] > 300


def _kth(argv: list[str]) -> int:
    """``kth show`` / ``kth bench env`` parsed by their own modules (the full CLI also imports torch)."""
    import argparse

    from launch.bench import env as bench_env
    from launch.commands import show as cmd_show

    parser = argparse.ArgumentParser(prog="kth")
    commands = parser.add_subparsers(dest="command", required=True)
    cmd_show.register(commands)
    bench = commands.add_parser("bench").add_subparsers(dest="bench", required=True)
    bench_env.register(bench)
    args = parser.parse_args(argv)
    return args.func(args)


def test_kth_show_and_bench(tmp_path, capsys):
    main = _kth
    png = tmp_path / "layout.png"
    assert main(["show", "--scenario", "3a5m", "--seed", "0", "--episode", "2", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    core = MNTBatch(scenario_config("3a5m"), 1)
    core.reset([0], 2)
    x, y = core.target[0].tolist()
    assert f"target at ({x}, {y})" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = tmp_path / "bench.json"
    assert main(["bench", "env", "--seconds", "0.05", "--fields", "50", "--json", str(report)]) == 0
    figures = json.loads(report.read_text())
    assert figures["vector_agent_steps_per_s"] > 0 and figures["parallel_env_steps_per_s"] > 0
    assert figures["config"]["scenario"] == "3a5m" and figures["config"]["fields"] == 50


def test_a_refused_reset_changes_nothing():
    env = parallel_env("3a5m")
    env.reset(seed=5)
    env.reset()
    before = (env.episode_seed, env.episode, env.batch.pos.tolist(), list(env.agents))
    with pytest.raises(ValueError, match="outside"):
        env.reset(seed=9, options={"layout": {"agents": [[0, 0], [1, 1], [99, 9]], "target": [5, 5],
                                              "mines": [[2, 2], [3, 3], [4, 4], [6, 6], [7, 7]]}})
    assert (env.episode_seed, env.episode, env.batch.pos.tolist(), list(env.agents)) == before
    env.reset()
    assert (env.episode_seed, env.episode) == (5, 2)


# ----------------------------------------------------------------- time-outs: feasible actions for bootstrapping
_STEP = [(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)]  # N, NE, ... NW as (dx, dy), y down


def _feasible_by_hand(x: int, y: int, bearing: int, size: int) -> list[int]:
    """Turn by -90, -45, 0, 45, 90 degrees, then the move stays on the field (SPEC's feasibility, restated)."""
    out = []
    for a in range(5):
        dx, dy = _STEP[(bearing + a - 2) % 8]
        out.append(int(0 <= x + dx < size and 0 <= y + dy < size))
    return out


def test_a_timed_out_agent_carries_its_final_cells_feasible_actions():
    env = parallel_env("3a5m", max_steps=2)
    seen = 0
    for episode in range(40):
        obs, infos = env.reset(seed=5, options={"episode": episode})
        while env.agents:
            acts = {a: int(infos[a]["action_mask"].argmax()) for a in env.agents}
            obs, rew, term, trunc, infos = env.step(acts)
            b = env.batch
            for a in trunc:
                i = env.agent_name_mapping[a]
                if trunc[a]:
                    seen += 1
                    assert infos[a]["outcome"] == "timeout" and not infos[a]["action_mask"].any()  # PettingZoo's way
                    f = infos[a]["feasible"]
                    assert f.dtype == np.int8 and f.shape == (5,)
                    hand = _feasible_by_hand(int(b.x[0, i]), int(b.y[0, i]), int(b.bearing[0, i]), 16)
                    assert f.tolist() == hand and any(hand)
                    assert f.tolist() == b.feasible_mask()[0, i].astype(int).tolist()  # what the engine bootstraps over
                else:
                    assert "feasible" not in infos[a]
    assert seen > 20


def test_a_plain_learner_bootstraps_a_time_out_over_feasible():
    """A user's I-DQN on the env: the time-out target r + gamma * max over infos["feasible"] is finite and
    the update keeps the network finite; over the all-zero action_mask it would be -inf."""
    import torch

    torch.manual_seed(0)
    env = parallel_env("3a5m", max_steps=3)
    net = torch.nn.Sequential(torch.nn.Linear(28, 16), torch.nn.Sigmoid(), torch.nn.Linear(16, 5))
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    gamma, timeouts = 0.5, 0
    for episode in range(20):
        obs, infos = env.reset(seed=1, options={"episode": episode})
        while env.agents:
            acts = {a: int(infos[a]["action_mask"].argmax()) for a in env.agents}
            last = {a: obs[a] for a in env.agents}
            obs, rew, term, trunc, infos = env.step(acts)
            for a, act in acts.items():
                with torch.no_grad():
                    q_next = net(torch.as_tensor(obs[a]))
                if term[a]:
                    target = torch.tensor(rew[a])
                else:
                    mask = torch.as_tensor(infos[a]["feasible"] if trunc[a] else infos[a]["action_mask"]).bool()
                    if trunc[a]:
                        timeouts += 1
                        zero = torch.as_tensor(infos[a]["action_mask"]).bool()
                        assert torch.isinf(torch.where(zero, q_next, -torch.inf).max())  # the trap
                    best = torch.where(mask, q_next, -torch.inf).max()
                    assert torch.isfinite(best) and best == q_next[mask].max()
                    target = rew[a] + gamma * best
                loss = (net(torch.as_tensor(last[a]))[act] - target) ** 2
                opt.zero_grad()
                loss.backward()
                opt.step()
    assert timeouts > 10
    assert all(torch.isfinite(p).all() for p in net.parameters())


def test_agent_colours_stand_apart_from_the_target_and_each_other():
    """In a render, no agent's colour is close to the target's green (agent 2's tab10 green was, 41 apart)."""
    from env_server.render import PALETTE, TARGET_FILL

    colours = np.array(PALETTE, float)
    assert (np.linalg.norm(colours - np.array(TARGET_FILL, float), axis=1) >= 80).all()
    pairs = [np.linalg.norm(a - b) for i, a in enumerate(colours) for b in colours[i + 1:]]
    assert min(pairs) >= 60
    picture = parallel_env("3a5m", render_mode="rgb_array")
    picture.reset(seed=0)
    image = picture.render().reshape(-1, 3)
    assert (image == TARGET_FILL).all(-1).any() and (image == PALETTE[2]).all(-1).any()  # both are drawn as declared
