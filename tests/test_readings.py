"""The paper's open readings as options (docs/spec.md section 6): each option's effect by hand,
KT-Hybrid with E = 0 and replay learning is eTL without mutation, bad input, and the records."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from test_learner import NEXT_MASK, check_update, end, make_learner, prepared, snapshot, transitions

from agent_node.config import LearnerConfig, TransferConfig, readings
from agent_node.methods import Phase, check_transfer_options, make_method
from env_server.mnt_core import MNTBatch, MNTConfig, Outcome, scenario_config
from launch import reading_sets
from launch.cli import main as kth
from launch.sweep.config import SweepConfig
from launch.sweep.engine import SweepEngine
from protocol.keyed_random import Purpose, uniforms

ONLINE = Phase(share=False, advice="kt", learning="online")


# ------------------------------------------------------------------ --boost-learning, --boost-window, --boost-lr
def test_boost_phase_follows_the_options():
    default = make_method("kt-hybrid", 100).phase(10)
    assert (default.advice, default.learning, default.lr) == ("kt", "online", None)
    tc = TransferConfig(boost_learning="window", boost_window=64, boost_lr=0.1, boost_advice="off")
    m = make_method("kt-hybrid", 100, 20, tc)
    assert m.phase(19).share and m.phase(19).learning == "replay"  # the Igniting phase is unchanged
    assert (m.phase(20).advice, m.phase(20).learning, m.phase(20).lr) == (None, "window", 0.1)
    assert make_method("etl", 100, None, tc).phase(50).advice == "kt"  # other methods ignore the Boosting readings


def test_boost_lr_scales_the_online_step():
    # the time-out case of test_learner: y = 0.625, q = 0.5, dz3 = -0.0625; b3[3] = -lr * dz3 = 0.1 * 0.0625
    lr = prepared(1, batch_size=1)
    own = transitions([0.25], [3], [False], next_mask=[NEXT_MASK])
    end(lr, Phase(share=False, advice="kt", learning="online", lr=0.1), own, np.array([True]))
    check_update(lr, 0, 3, 0.00625)


def test_window_holds_only_the_latest_own_transitions_and_starts_empty():
    window = Phase(share=False, advice="kt", learning="window")
    lr = prepared(1, batch_size=2, transfer_cfg=TransferConfig(boost_learning="window", boost_window=2))
    assert lr.window.size.tolist() == [0]
    online_before = snapshot(lr.online)
    own = transitions([0.25], [3], [False], next_mask=[NEXT_MASK])
    end(lr, window, own, np.array([True]))  # one transition < a minibatch of 2: no update yet
    assert lr.window.size.tolist() == [1] and lr.tau.tolist() == [0]
    assert all(torch.equal(p, q) for p, q in zip(lr.online.tensors(), online_before))
    end(lr, window, own, np.array([True]))  # two copies of one transition: the batch mean is the single step
    assert lr.window.size.tolist() == [2] and lr.buffer.size.tolist() == [0]  # the replay buffer is not written
    check_update(lr, 0, 3, 0.03125)
    # a third transition overwrites the oldest: the window holds the latest two (reward 0.5 and 0.25)
    newer = transitions([0.5], [1], [True], next_mask=[NEXT_MASK])
    end(lr, window, newer, np.array([True]))
    rewards = sorted(lr.window.data[:, 2 * 3 + 1].tolist())
    assert rewards == [0.25, 0.5]


def test_window_of_one_with_batch_one_is_online_learning():
    tc = TransferConfig(boost_learning="window", boost_window=1)
    a, b = make_learner(1, batch_size=1, transfer_cfg=tc), make_learner(1, batch_size=1)
    window = Phase(share=False, advice="kt", learning="window")
    for t, r in enumerate([0.2, 0.7, 0.1]):
        own = transitions([r], [t % 5], [False], next_mask=[NEXT_MASK])
        end(a, window, own, np.array([True]), step=t)
        end(b, ONLINE, own, np.array([True]), step=t)
    assert all(torch.equal(p, q) for p, q in zip(a.online.tensors(), b.online.tensors()))


def test_window_rides_in_checkpoints_and_shard_slices():
    tc = TransferConfig(boost_learning="window", boost_window=3)
    lr = make_learner(4, batch_size=1, transfer_cfg=tc)
    window = Phase(share=False, advice="kt", learning="window")
    end(lr, window, transitions([0.1, 0.2, 0.3, 0.4], [0, 1, 2, 3], [False] * 4), np.ones(4, bool))
    state = lr.state_dict()
    parts = [lr.slice_state(state, 0, 1), lr.slice_state(state, 1, 4)]
    assert parts[1]["window.data"].shape[0] == 3 * 3
    joined = lr.concat_states(parts)
    assert all(np.array_equal(joined[k], state[k]) for k in state)
    other = make_learner(4, batch_size=1, transfer_cfg=tc)
    other.load_state_dict(state)
    assert np.array_equal(other.window.data, lr.window.data) and other.window.size.tolist() == [1, 1, 1, 1]


# ------------------------------------------------------------------ --tau-unit, --share-a, --share-b
def test_tau_unit_episodes_counts_episodes_not_updates():
    # Q = 0.001, Qbar = 0.1. updates: tau = 0, f = 0.001 (1 + e^5) = 0.1494 > 0.1 -> share;
    # episodes at episode 10,000: f = 0.001 (1 + e^-5) = 0.00100674 < 0.1 -> no share.
    assert 0.001 * (1 + math.exp(5)) > 0.1 > 0.001 * (1 + math.exp(5 - 10))
    q, acted = np.array([0.001]), np.array([True])
    for unit, expect in (("updates", True), ("episodes", False)):
        lr = make_learner(1, n_agents=2, transfer_cfg=TransferConfig(tau_unit=unit))
        lr.q_slots[0, 1] = 0.1
        assert lr.share(q, acted, 10_000).tolist() == [expect]
    # episodes at episode 0 with a = 2, b = 0.5: f = 0.001 (1 + e^2) = 0.00839 < 0.1 -> no share
    lr = make_learner(1, n_agents=2, transfer_cfg=TransferConfig(tau_unit="episodes", share_a=2.0, share_b=0.5))
    lr.q_slots[0, 1] = 0.1
    assert lr.share(q, acted, 0).tolist() == [False]
    lr.q_slots[0, 1] = 0.008  # 0.00839 > 0.008 -> share
    assert lr.share(q, acted, 0).tolist() == [True]


# ------------------------------------------------------------------ --ask-prob
def test_ask_prob_is_a_keyed_draw_per_acting_agent_and_step():
    active = np.array([True, True, False, True])
    u = uniforms(np.zeros(4, np.int64)[None, :], np.arange(4)[None, :], 7, np.arange(30)[:, None], Purpose.ASK, 1)
    asked = {}
    for p in (0.0, 0.5, 1.0):
        lr = make_learner(4, transfer_cfg=TransferConfig(ask_prob=p))
        asked[p] = np.array([lr.ask("kt", np.zeros((4, 3), np.float32), active, 7, t) for t in range(30)])
        assert np.array_equal(asked[p], active[None, :] & (u[..., 0] < p))
    assert asked[0.0].sum() == 0 and np.array_equal(asked[1.0], np.tile(active, (30, 1)))
    assert 0 < asked[0.5][:, 0].sum() < 30  # some steps ask, some do not


# ------------------------------------------------------------------ --collision, --n-agents
def _collide(collision: str, reward_mode: str = "immediate"):
    """Two agents at (3, 3) and (5, 3), both facing south (target (4, 10)), step onto (4, 4) together."""
    b = MNTBatch(MNTConfig(n_agents=2, n_mines=0, collision=collision, reward_mode=reward_mode), 1)
    b.reset_layout([[(3, 3), (5, 3)]], [(4, 10)], [[]])
    assert b.bearing.tolist() == [[4, 4]]
    reward = b.step(np.array([[1, 3]]))  # turn to SE and to SW, move
    return b, reward


def test_collision_reference_pays_the_ordinary_reward_and_bootstraps():
    b, reward = _collide("terminal")
    assert b.pos.tolist() == [[[4, 4], [4, 4]]] and b.status.tolist() == [[Outcome.COLLISION] * 2]
    assert reward.tolist() == [[0.0, 0.0]]
    b, reward = _collide("reference")
    assert b.status.tolist() == [[Outcome.COLLISION] * 2]  # the agents still stop, as obstacles
    assert reward.tolist() == [[np.float32(1) / np.float32(7)] * 2]  # range 6 to the target: 1 / (1 + 6)
    b, reward = _collide("reference", "sparse")
    assert reward.tolist() == [[0.0, 0.0]]  # the sparse reward's ordinary reward off the target
    assert MNTConfig(collision="terminal").terminal_outcomes == (Outcome.TARGET, Outcome.MINE, Outcome.COLLISION)
    assert MNTConfig().terminal_outcomes == (Outcome.TARGET, Outcome.MINE)  # the default: the reference's rule


def test_n_agents_alone_keeps_mines_and_size():
    cfg = scenario_config("3a5m", n_agents=4)
    assert (cfg.n_agents, cfg.n_mines, cfg.size, cfg.name) == (4, 5, 16, "3a5m+n_agents=4")
    eng = SweepEngine(cfg, make_method("idqn", 2), 2, seeds=[0])
    assert eng.run_episode(0).outcomes.shape == (1, 4)


# ------------------------------------------------------------------ KT-Hybrid E = 0 with replay is eTL without mutation
def _episodes(method, switch=None, transfer=None, episodes=14, seeds=(3, 4)):
    tc = TransferConfig(**(transfer or {}))
    eng = SweepEngine(scenario_config("3a5m"), make_method(method, episodes, switch, tc), episodes, seeds=list(seeds),
                      transfer_cfg=tc)
    runs = [eng.run_episode(e) for e in range(episodes)]
    return np.stack([r.outcomes for r in runs]), np.stack([r.messages for r in runs])


def test_kt_hybrid_from_episode_zero_with_replay_is_etl_without_mutation(one_thread):
    kt = _episodes("kt-hybrid", 0, {"boost_learning": "replay"})
    etl = _episodes("etl", None, {"etl_mutation": 0.0})
    assert np.array_equal(kt[0], etl[0]) and np.array_equal(kt[1], etl[1])
    assert kt[1][..., 1].sum() > 0 and kt[1][..., 0].sum() == 0  # advice, no sharing
    online = _episodes("kt-hybrid", 0)  # the default reading differs (and so the test can fail)
    assert not np.array_equal(online[0], kt[0])


def test_boost_advice_off_asks_nobody(one_thread):
    outcomes, messages = _episodes("kt-hybrid", 5, {"boost_advice": "off"}, episodes=10)
    assert messages[:5, :, 0].sum() > 0 and messages[5:].sum() == 0 and messages[..., 1:].sum() == 0


@pytest.fixture
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# ------------------------------------------------------------------ bad input, help, records
@pytest.mark.parametrize("argv,needle", [
    (["--boost-learning", "buffer"], "--boost-learning must be one of online, replay, window, got 'buffer'"),
    (["--boost-learning", "window", "--boost-window", "0"], "--boost-window must be >= 1, got 0"),
    (["--boost-lr", "0"], "--boost-lr must be > 0, got 0"),
    (["--boost-lr", "inf"], "--boost-lr must be finite"),
    (["--lr", "nan"], "--lr must be finite"),
    (["--ask-prob", "1.5"], "--ask-prob must be <= 1, got 1.5"),
    (["--ask-prob", "-0.1"], "--ask-prob must be >= 0"),
    (["--tau-unit", "steps"], "--tau-unit must be one of updates, episodes"),
    (["--collision", "soft"], "--collision must be one of terminal, reference"),
    (["--boost-window", "100"], "--boost-window applies to --boost-learning window"),
    (["--boost-learning", "window", "--boost-window", "8"], "smaller than a minibatch"),
    (["--methods", "idqn,etl", "--boost-lr", "0.1"], "--boost-lr applies to the Boosting phase"),
    (["--methods", "idqn,metl-es", "--ask-prob", "0.5"], "--ask-prob applies to the KT advice rules"),
])
@pytest.mark.parametrize("command", ["sweep", "run"])
def test_bad_readings_fail_in_one_line_before_any_work(tmp_path, capsys, command, argv, needle):
    if command == "run" and "--methods" in argv:
        argv = ["--method", argv[1].split(",")[0]] + argv[2:]
    elif command == "run":  # kth run's default (metl-es, the main job) has no Boosting phase; the sweep's include one
        argv = ["--method", "kt-hybrid", *argv]
    out = tmp_path / "out"
    assert kth([command, "--out", str(out), "--episodes", "10", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("command", ["sweep", "run"])
def test_help_shows_every_reading_with_its_default(command, capsys):
    with pytest.raises(SystemExit):
        kth([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for needle in ("--boost-learning {online,replay,window}", "(default: online)", "--boost-window",
                   "(default: 1000)", "(default: the learner's --lr)", "--boost-advice {on,off}", "(default: on)",
                   "--tau-unit {updates,episodes}", "(default: updates)", "--share-a", "(default: 5)", "--share-b",
                   "(default: 0.001)", "--ask-prob", "--collision {terminal,reference}", "(default: reference)",
                   "--reward-mode {immediate,sparse}", "(default: sparse)", "--gamma", "(default: 0.9)",
                   "--reading-set {reference,immediate,sparse-combination}", "(default: reference)",
                   "--n-agents", "(default: the scenario's)"):
        assert needle in text, needle


def test_readings_recorded_and_reported(tmp_path, capsys):
    out = tmp_path / "sw"
    assert kth(["sweep", "--methods", "kt-hybrid", "--seeds", "1", "--episodes", "4", "--block", "2", "--workers", "1",
                "--no-progress", "--out", str(out), "--reading-set", "immediate", "--collision", "reference",
                "--boost-learning", "replay", "--n-agents", "2"]) == 0
    notes = capsys.readouterr().err
    assert "--collision reference is used, not terminal of the reading set 'immediate'" in notes
    assert "--boost-learning replay is used, not online of the reading set 'immediate'" in notes
    cfg = json.loads((out / "config.json").read_text())
    # config.json names every reading the set fixes, the options given over it
    assert cfg["config"]["reading_set"] == "immediate"
    assert cfg["config"]["env_overrides"] == {"collision": "reference", "n_agents": 2, "reward_mode": "immediate"}
    assert cfg["config"]["learner"] == {"gamma": 0.5} and cfg["config"]["transfer"] == {"boost_learning": "replay"}
    assert cfg["readings"] | {} == json.loads((out / "summary.json").read_text())["readings"]
    r = cfg["readings"]
    assert (r["collision"], r["boost_learning"], r["n_agents"], r["boost_lr"], r["ask_prob"], r["tau_unit"]) == (
        "reference", "replay", 2, 0.5, 1.0, "updates")
    assert kth(["report", str(out)]) == 0
    text = capsys.readouterr().out
    assert "*immediate + boost_learning replay + collision reference + n_agents 2*" in text
    assert "**collision reference**" in text and "**boost_learning replay**" in text and "tau_unit updates," in text


def test_reading_sets_fix_what_they_say_and_the_default_set_is_the_configs_defaults():
    assert reading_sets.resolved("reference") == readings(MNTConfig(), LearnerConfig(), TransferConfig())
    assert {k: reading_sets.resolved("immediate")[k] for k in ("reward_mode", "gamma", "collision", "boost_learning")} \
        == {"reward_mode": "immediate", "gamma": 0.5, "collision": "terminal", "boost_learning": "online"}
    combo = reading_sets.resolved("sparse-combination")
    assert combo == reading_sets.resolved("reference") | {"boost_learning": "replay"}
    assert reading_sets.describe(combo) == "sparse-combination"
    assert reading_sets.describe(combo | {"etl_mutation": 0.0}) == "sparse-combination + etl_mutation 0.0"
    assert reading_sets.describe(combo, "immediate") == ("immediate + boost_learning replay + collision reference"
                                                         " + reward_mode sparse + gamma 0.9")


@pytest.mark.parametrize("command", ["sweep", "run"])
def test_an_unknown_reading_set_lists_the_known_ones(command, tmp_path, capsys):
    assert kth([command, "--reading-set", "mine", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"kth {command}: error: --reading-set: unknown reading set 'mine'; known: reference, immediate, "
                   "sparse-combination"]


def test_a_reading_set_written_in_a_config_reruns_the_same_readings():
    cfg = SweepConfig(methods=["etl"], episodes=10, reading_set="sparse-combination", transfer={"etl_mutation": 0.0})
    again = SweepConfig.from_json(cfg.to_json())
    assert again.readings() == cfg.readings() == reading_sets.resolved("sparse-combination") | {"etl_mutation": 0.0}
    cfg.validate()  # the set's Boosting reading is no option given for eTL


def test_transfer_options_need_a_method_that_uses_them():
    check_transfer_options(["kt-hybrid"], {"boost_lr": 0.1, "ask_prob": 0.5})
    check_transfer_options(["etl"], {"ask_prob": 0.5})
    with pytest.raises(ValueError, match="--boost-advice applies to the Boosting phase"):
        check_transfer_options(["etl", "metl-es"], {"boost_advice": "off"})


def test_plots_of_one_method_at_several_e_draw_a_named_curve_per_dir(tmp_path):
    """``kth report A B --plots``: KT-Hybrid in two dirs (another E) is two curves named by their readings and E,
    coloured apart from each other and from I-DQN's own colour, and no single E line is drawn for the two."""
    import pyarrow.parquet as pq

    from launch.report.load import switch_episode
    from launch.sweep.plots import COLORS, _colors

    dirs = []
    for e, methods in ((1, "idqn,kt-hybrid"), (3, "kt-hybrid")):
        dirs.append(tmp_path / f"E-{e}")
        assert kth(["sweep", "--methods", methods, "--seeds", "2", "--episodes", "4", "--block", "2", "--workers", "1",
                    "--switch-episode", str(e), "--no-progress", "--out", str(dirs[-1])]) == 0
    assert switch_episode(dirs[:1]) == 1 and switch_episode(dirs) is None
    assert kth(["report", *map(str, dirs), "--plots", str(tmp_path / "plots")]) == 0
    names = set(pq.read_table(tmp_path / "plots" / "metrics.parquet").column("method").to_pylist())
    assert names == {"idqn", "kt-hybrid [reference, E = 1]", "kt-hybrid [reference, E = 3]"}
    assert (tmp_path / "plots" / "success.png").stat().st_size > 0
    colors = _colors(sorted(names))
    assert colors["idqn"] == COLORS["idqn"] and len(set(colors.values())) == 3
