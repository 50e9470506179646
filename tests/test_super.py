"""SUPER (docs/spec.md section 3.5): the window quantile, the TD error, the share decision by hand, bandwidth 0
plays I-DQN's episodes, bandwidth 1 shares every transition, its state in checkpoints, kth run equal to the engine,
its readings, kth report and kth scale, and bad input in every command that takes its options."""

from __future__ import annotations

import numpy as np
import pytest

from agent_node.config import LearnerConfig, TransferConfig
from agent_node.learner import BatchedLearner
from agent_node.methods import make_method
from agent_node.replay import Transitions
from agent_node.sharing import SHARING_RULES, window_quantile
from env_server.mnt_core import scenario_config
from launch.cli import main as kth
from launch.sweep.engine import SweepEngine

SUPER = SHARING_RULES["super"]


def test_window_quantile_interpolates_like_numpy_over_the_filled_entries():
    # [1, 2, 3, 4] at 0.9: position 3 * 0.9 = 2.7 between 3 and 4 -> 3.7; the unfilled tail is ignored
    window = np.array([[4.0, 1.0, 3.0, 2.0, 99.0, 99.0], [5.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    got = window_quantile(window, np.array([4, 1]), 0.9)
    assert got.tolist() == pytest.approx([3.7, 5.0])
    rng = np.random.default_rng(0)
    w = rng.random((5, 50))
    filled = np.array([1, 2, 17, 49, 50])
    for p in (0.0, 0.1, 0.5, 0.9, 1.0):
        want = [np.percentile(w[k, :f], p * 100) for k, f in enumerate(filled)]
        assert window_quantile(w, filled, p) == pytest.approx(want, abs=1e-12)


def _learner(transfer: TransferConfig) -> BatchedLearner:
    return BatchedLearner(LearnerConfig(), transfer, 4, np.array([3]), np.array([0]), 2, 30, (SUPER,))


def _transition(rng, terminal: bool) -> Transitions:
    mask = np.array([[True, False, True, True, False]])
    return Transitions(rng.random((1, 4), dtype=np.float32), np.array([2]), np.array([rng.random()], np.float32),
                       rng.random((1, 4), dtype=np.float32), mask, np.array([terminal]))


def test_td_error_is_the_learners_target_minus_q_before_any_update():
    lr, rng = _learner(TransferConfig()), np.random.default_rng(1)
    for terminal in (False, True):  # the target network is the online one until the first sync
        own = _transition(rng, terminal)
        q = lr.q_values(own.obs)[0, 2].astype(np.float64)
        best = 0.0 if terminal else lr.q_values(own.next_obs)[0][own.next_mask[0]].max()
        want = float(own.reward[0]) + lr.cfg.gamma * float(best) - q
        assert lr.td_errors(own, np.array([q]))[0] == pytest.approx(want, rel=1e-6)


def test_shares_above_the_quantile_of_the_window_with_the_current_transition_in_it():
    window, bandwidth = 5, 0.25
    lr, rng = _learner(TransferConfig(super_bandwidth=bandwidth, super_window=window)), np.random.default_rng(2)
    seen: list[float] = []
    decisions = []
    for step in range(12):
        own = _transition(rng, step % 4 == 3)
        q = lr.q_values(own.obs)[:, 2].astype(np.float64)
        td = abs(lr.td_errors(own, q)[0])
        seen.append(td)
        shared = lr.share(q, np.array([True]), 0, own, rule="super")[0]
        threshold = np.percentile(seen[-window:], (1 - bandwidth) * 100)
        assert shared == (td > threshold), step
        decisions.append(shared)
    assert any(decisions) and not all(decisions)  # the test can fail both ways
    assert not lr.share(q, np.array([False]), 0, own, rule="super")[0]  # a done agent shares nothing
    assert lr.rule_state["super.seen"].tolist() == [12]  # ... and adds nothing to its window


def _episodes(name: str, episodes: int, transfer: dict | None = None):
    cfg = TransferConfig(**(transfer or {}))
    engine = SweepEngine(scenario_config("3a5m"), make_method(name, episodes, None, cfg), episodes, [4, 5],
                         transfer_cfg=cfg)
    results = engine.run_block(0, episodes)
    return engine, np.stack([r.outcomes for r in results]), np.stack([r.messages for r in results])


def test_bandwidth_zero_plays_idqns_episodes_and_one_shares_every_transition():
    _, idqn, _ = _episodes("idqn", 20)
    _, none, sent = _episodes("super", 20, {"super_bandwidth": 0.0})
    assert sent.sum() == 0 and np.array_equal(none, idqn)
    _, some, sent = _episodes("super", 20)
    assert sent[..., 0].sum() > 0 and not np.array_equal(some, idqn)  # the default shares, and it changes episodes
    every = SweepEngine(scenario_config("3a5m"), make_method("super", 6), 6, [4, 5],
                        transfer_cfg=TransferConfig(super_bandwidth=1.0)).run_block(0, 6)
    for r in every:  # one broadcast per acting agent and step, nothing else
        assert r.messages[:, 0].tolist() == r.agent_steps.tolist() and r.messages[:, 1:].sum() == 0


def test_the_window_is_in_the_checkpoint_and_a_restored_engine_goes_on_the_same():
    cfg, method = scenario_config("3a5m"), make_method("super", 12)
    whole, fresh = SweepEngine(cfg, method, 12, [4, 5]), SweepEngine(cfg, method, 12, [4, 5])
    whole.run_block(0, 8)
    state = whole.state_dict()
    assert state["super.td"].shape == (6, 1500) and (state["super.seen"] > 0).all()
    fresh.load_state_dict({k: v.copy() for k, v in state.items()})
    assert np.array_equal(fresh.learner.rule_state["super.td"], state["super.td"])
    for e in range(8, 12):
        a, b = whole.run_episode(e), fresh.run_episode(e)
        assert np.array_equal(a.outcomes, b.outcomes) and np.array_equal(a.messages, b.messages)


@pytest.mark.parametrize("argv,needle", [
    (["--methods", "super", "--super-bandwidth", "1.5"], "--super-bandwidth must be <= 1, got 1.5"),
    (["--methods", "super", "--super-bandwidth", "-0.1"], "--super-bandwidth must be >= 0"),
    (["--methods", "super", "--super-bandwidth", "nan"], "--super-bandwidth must be finite"),
    (["--methods", "super", "--super-window", "0"], "--super-window must be >= 1, got 0"),
    (["--methods", "idqn,metl-es", "--super-window", "10"], "--super-window applies to SUPER's selective sharing"),
    (["--methods", "etl", "--super-bandwidth", "0.2"], "--super-bandwidth applies to SUPER's selective sharing"),
])
def test_bad_super_options_fail_in_one_line(tmp_path, capsys, argv, needle):
    out = tmp_path / "out"
    assert kth(["sweep", "--out", str(out), "--episodes", "10", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()


def test_a_super_sweep_runs_from_the_command_line_and_kth_report_has_its_rows(tmp_path, capsys):
    import json

    out = tmp_path / "sw"
    assert kth(["sweep", "--methods", "super,idqn", "--seeds", "2", "--episodes", "20", "--block", "2", "--workers",
                "2", "--no-progress", "--out", str(out), "--super-bandwidth", "0.3", "--super-window", "40"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]) == {"super", "idqn"}
    config = json.loads((out / "config.json").read_text())
    transfer = config["config"]["transfer"]
    assert (transfer["super_bandwidth"], transfer["super_window"]) == (0.3, 40)
    for readings in (summary["readings"], config["readings"]):  # recorded as every rule's readings are
        assert (readings["super_bandwidth"], readings["super_window"]) == (0.3, 40)
    capsys.readouterr()
    assert kth(["report", str(out), "--messages", "--baseline", "idqn"]) == 0
    text = capsys.readouterr().out
    row = next(line for line in text.splitlines() if line.startswith("| super | ") and "%" in line)
    assert row.endswith("| - |")  # not in the paper's Table 1
    assert "*reference + super_bandwidth 0.3 + super_window 40*" in text
    assert "**super_bandwidth 0.3**, **super_window 40**" in text
    paired = next(line for line in text.splitlines() if line.startswith("| super | ") and "/2 |" in line)
    assert paired.count("/2") == 2
    messages = next(line for line in text.splitlines() if line.startswith(f"| {out} | super |"))
    assert float(messages.split("|")[3].split()[0]) > 0  # experiences per episode in the first 10 %


@pytest.mark.parametrize("argv,needle", [
    (["--method", "super", "--super-bandwidth", "1.5"], "--super-bandwidth must be <= 1, got 1.5"),
    (["--method", "super", "--super-bandwidth", "-0.1"], "--super-bandwidth must be >= 0"),
    (["--method", "super", "--super-window", "0"], "--super-window must be >= 1, got 0"),
    (["--method", "etl", "--super-bandwidth", "0.2"], "--super-bandwidth applies to SUPER's selective sharing"),
    (["--method", "idqn", "--super-window", "10"], "--super-window applies to SUPER's selective sharing"),
])
def test_bad_super_options_of_kth_run_fail_in_one_line_before_any_process(tmp_path, capsys, argv, needle):
    out = tmp_path / "run"
    assert kth(["run", "--episodes", "4", "--out", str(out), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()


@pytest.mark.slow
def test_kth_run_plays_the_engines_super_episodes_and_bandwidth_zero_plays_idqns(tmp_path):
    """Real processes: with --super-bandwidth 0.3 --super-window 40 the engine's episodes and counts, every exp and
    skip recorded (one of the two per acted step and agent); with 0 I-DQN's episodes, a skip per acted step."""
    import json

    from protocol.recording import open_record
    from test_runtime import engine, kth_run

    episodes, seed = 10, 3
    for bandwidth, window in ((0.3, 40), (0.0, 1500)):
        out = tmp_path / f"b{bandwidth}"
        proc = kth_run(out, "super", episodes, seed, "--super-bandwidth", str(bandwidth), "--super-window",
                       str(window), cli=False)
        assert proc.returncode == 0, proc.stderr
        ep = np.load(out / "episodes.npz")
        want = engine("super", episodes, seed, transfer={"super_bandwidth": bandwidth, "super_window": window})
        assert np.array_equal(ep["outcomes"], want[0]) and np.array_equal(ep["messages"], want[1])
        summary = json.loads((out / "summary.json").read_text())
        shared = int(want[1][:, 0].sum())
        assert summary["transfer_messages"]["experience"] == shared and summary["rejected_messages"] == {}
        assert summary["received_messages"]["experience"] == 2 * shared
        readings = summary["readings"]
        assert (readings["super_bandwidth"], readings["super_window"]) == (bandwidth, window)
        assert json.loads((out / "run_config.json").read_text())["readings"] == readings
        sent = open_record(out).counts()
        assert sent.get("experience", 0) == shared and sent["skip"] == summary["agent_steps"] - shared
        if bandwidth == 0.0:
            assert shared == 0 and np.array_equal(ep["outcomes"], engine("idqn", episodes, seed)[0])
        else:
            assert shared > 0


def test_kth_scale_takes_super_and_predicts_its_slopes_from_its_rule(tmp_path):
    import json

    from launch.scale.fit import predicted

    grows = SUPER.grows["experience"]
    assert predicted("sent_experience", "super") == grows and grows[0] == 1.0
    assert predicted("sent_total", "super") == (1.0, "Eq. 17's form")
    assert predicted("sent_advice_reply", "super") == (None, "")  # a kind it does not send
    out = tmp_path / "scale"
    assert kth(["scale", "--methods", "super", "--n", "2,3", "--steps", "report", "--out", str(out)]) == 0
    assert json.loads((out / "study.json").read_text())["methods"] == ["super"]


@pytest.mark.parametrize("cell,needle", [
    ('methods = ["super"]\n[options]\nepisodes = 4\n[readings.wide]\nsuper-bandwidth = 2.0\n',
     "cell 3a5m / wide / super / 0-1: --super-bandwidth must be <= 1, got 2"),
    ('methods = ["super"]\n[options]\nepisodes = 4\n[readings.short]\nsuper-window = 0\n',
     "--super-window must be >= 1, got 0"),
    ('methods = ["etl"]\n[options]\nepisodes = 4\n[readings.short]\nsuper-window = 10\n',
     "--super-window applies to SUPER's selective sharing"),
])
def test_bad_super_options_of_a_grid_cell_fail_in_one_line_before_any_work(tmp_path, capsys, cell, needle):
    grid = tmp_path / "grid.toml"
    grid.write_text('scenarios = ["3a5m"]\nseed-ranges = ["0-1"]\n' + cell)
    out = tmp_path / "out"
    assert kth(["grid", str(grid), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not out.exists()


@pytest.mark.parametrize("method,transfer,needle", [
    ("super", '{"super_bandwidth": 2.0}', "configuration error: --super-bandwidth must be <= 1, got 2"),
    ("etl", '{"super_window": 5}', "--super-window applies to SUPER's selective sharing"),
])
def test_bad_super_options_of_an_agent_node_fail_at_its_start(method, transfer, needle):
    """The node refuses them before it opens a session (nothing listens at the endpoint it is given)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "agent_node", "--agent", "0", "--method", method, "--episodes", "3",
                           "--run-id", "bad", "--transfer", transfer, "--connect", "tcp/127.0.0.1:9"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and needle in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr


def test_the_env_server_takes_no_share_count_in_a_super_action(tmp_path):
    """SUPER's decision comes after the observation (an exp or a skip): its actions announce nothing, so an act with
    shared 1 is out of place; a MeTL-ES act may carry 1."""
    from env_server.node import EnvServer, EnvServerConfig
    from protocol.messages import Action

    active, step = np.ones(3, bool), (0, 0)
    for method, why in (("super", "super shares after the observation"), ("metl-es", None)):
        server = EnvServer(EnvServerConfig(method=method, episodes=3, run_id="x", out=str(tmp_path / method)))
        got = server._misplaced(Action(0, 0, 1, 2, 1), {}, step, active)
        assert (got is None) if why is None else why in got, got
        assert server._misplaced(Action(0, 0, 1, 2, 0), {}, step, active) is None
