"""Greedy evaluation (``--eval-every K --eval-episodes M``) in both runtimes: it changes nothing of
training, episode for episode; ``kth run`` gives the engine's evaluation; bad input fails first."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from agent_node.methods import make_method
from env_server.mnt_core import MNTBatch, scenario_config
from launch.cli import main as kth
from launch.sweep.engine import SweepEngine
from launch.sweep.metrics import eval_summary, eval_table
from protocol import evaluation
from protocol.keyed_random import Purpose


@pytest.mark.parametrize("argv,message", [
    (["--eval-every", "5"], "--eval-every needs --eval-episodes"),
    (["--eval-episodes", "3"], "--eval-episodes needs --eval-every"),
    (["--eval-every", "0", "--eval-episodes", "3"], "--eval-every must be >= 1, got 0"),
    (["--eval-every", "5", "--eval-episodes", "-1"], "--eval-episodes must be >= 1, got -1"),
])
@pytest.mark.parametrize("command", ["sweep", "run"])
def test_bad_eval_options_fail_before_any_work(tmp_path, capsys, command, argv, message):
    out = tmp_path / "out"
    assert kth([command, "--episodes", "10", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_schedule_by_hand():
    assert evaluation.points(10, 3) == [3, 6, 9] and evaluation.points(9, 3) == [3, 6, 9]
    assert evaluation.points(10, None) == []
    assert [d for d in range(11) if evaluation.follows(d, 5)] == [5, 10]


def test_evaluation_layouts_are_their_own_stream():
    env = MNTBatch(scenario_config("3a5m"), 2)
    env.reset([4, 5], 1)
    training = env.pos.copy(), env.mines.copy()
    env.reset([4, 5], 1, Purpose.EVAL_LAYOUT)
    first = env.pos.copy(), env.mines.copy()
    env.reset([4, 5], 1, Purpose.EVAL_LAYOUT)
    assert np.array_equal(env.pos, first[0]) and np.array_equal(env.mines, first[1])
    assert not (np.array_equal(first[0], training[0]) and np.array_equal(first[1], training[1]))


def test_eval_rows_and_summary_by_hand():
    # 2 seeds, M = 2 episodes, 3 agents. Seed 0: 4 of 6 reach the target, 1 mine, 1 time-out; seed 1: 1 of 6.
    outcomes = np.array([[[1, 1, 2], [1, 1, 4]], [[1, 3, 3], [4, 4, 4]]], dtype=np.int8)
    first = eval_table("m", np.array([0, 1]), 0, 5, outcomes)
    assert first.column("eval_success").to_pylist() == pytest.approx([4 / 6, 1 / 6])
    assert first.column("eval_collision").to_pylist() == pytest.approx([0, 2 / 6])
    assert first.column("eval_timeout").to_pylist() == pytest.approx([1 / 6, 3 / 6])
    second = eval_table("m", np.array([0, 1]), 1, 10, np.ones_like(outcomes))  # every agent succeeds
    import pyarrow as pa

    summary, final, auc = eval_summary(pa.concat_tables([first, second]), np.array([0, 1]))
    assert final.tolist() == [1.0, 1.0] and summary["eval_success_final"] == 1.0
    assert summary["eval_curve"]["after_episodes"] == [5, 10]
    assert summary["eval_curve"]["mean"] == pytest.approx([2.5 / 6, 1.0])
    assert summary["eval_episodes"] == summary["eval_episodes_final"] == 2
    # the area: each seed's mean over its two points, (4/6 + 1) / 2 and (1/6 + 1) / 2
    assert auc.tolist() == pytest.approx([5 / 6, 7 / 12]) and summary["eval_success_auc"] == pytest.approx(17 / 24)


def test_the_final_evaluation_plays_its_own_count_whose_first_episodes_are_every_points(tmp_path):
    """--eval-final F: the last point plays F episodes on layouts 0 .. F - 1; an F-episode evaluation's first M
    episodes are the M of an ordinary point (same layouts, same greedy policy)."""
    out = tmp_path / "sw"
    argv = ["sweep", "--methods", "idqn", "--seeds", "2", "--episodes", "6", "--block", "3", "--workers", "1",
            "--no-progress", "--eval-every", "3", "--eval-episodes", "2"]
    assert kth(argv + ["--eval-final", "5", "--out", str(out)]) == 0
    ev = pq.read_table(out / "eval.parquet").to_pydict()
    assert list(zip(ev["after_episodes"], ev["episodes"])) == [(3, 2), (3, 2), (6, 5), (6, 5)]
    summary = json.loads((out / "summary.json").read_text())["methods"]["idqn"]
    assert (summary["eval_episodes"], summary["eval_episodes_final"]) == (2, 5)
    engine = SweepEngine(scenario_config("3a5m"), make_method("idqn", 6), 6, seeds=[0, 1])
    for e in range(6):
        engine.run_episode(e)
    assert np.array_equal(engine.evaluate(5)[:, :2], engine.evaluate(2))


@pytest.mark.parametrize("extra, message", [
    (["--eval-final", "5"], "--eval-final needs an evaluation after the last episode"),
    (["--eval-every", "4", "--eval-episodes", "2", "--eval-final", "5"], "--eval-every dividing --episodes 6"),
    (["--eval-every", "3", "--eval-episodes", "2", "--eval-final", "0"], "--eval-final must be >= 1, got 0")])
def test_a_final_evaluation_without_a_last_point_is_refused(extra, message, tmp_path, capsys):
    argv = ["sweep", "--methods", "idqn", "--seeds", "1", "--episodes", "6", "--out", str(tmp_path / "x")]
    assert kth(argv + extra) == 2
    assert message in capsys.readouterr().err


def _trace(method: str, episodes: int, evaluate_after: set[int], seeds=(3, 4), switch: int | None = None,
           m: int = 2):
    """Each episode's result and the final learner state of an engine that evaluates after ``evaluate_after``."""
    torch.set_num_threads(1)
    eng = SweepEngine(scenario_config("3a5m"), make_method(method, episodes, switch), episodes, seeds=list(seeds))
    results, evals = [], []
    for e in range(episodes):
        results.append(eng.run_episode(e))
        if e + 1 in evaluate_after:
            evals.append(eng.evaluate(m))
            evals.append(eng.evaluate(m))  # twice: an evaluation leaves nothing behind
    return results, evals, eng.state_dict()


@pytest.mark.parametrize("method,switch", [("kt-hybrid", 3), ("adhoc-td", None)])
def test_engine_evaluation_changes_nothing(method, switch):
    plain, _, plain_state = _trace(method, 7, set(), switch=switch)
    evaluated, evals, state = _trace(method, 7, {2, 3, 6}, switch=switch)
    for a, b in zip(plain, evaluated):
        for field in ("outcomes", "messages", "deliveries", "agent_steps"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert plain_state.keys() == state.keys()
    for k in state:
        assert np.array_equal(plain_state[k], state[k]), k
    assert all(np.array_equal(evals[i], evals[i + 1]) for i in range(0, len(evals), 2))
    assert evals[0].shape == (2, 2, 3) and set(np.unique(np.concatenate(evals))) <= {1, 2, 3, 4}


@pytest.mark.slow
def test_sweep_with_evaluation_equals_one_without(tmp_path, capsys):
    base = ["sweep", "--scenario", "3a5m", "--methods", "idqn,kt-hybrid", "--seeds", "2", "--seed", "3",
            "--episodes", "12", "--block", "5", "--no-progress"]
    assert kth([*base, "--workers", "1", "--out", str(tmp_path / "plain")]) == 0
    assert kth([*base, "--workers", "2", "--eval-every", "4", "--eval-episodes", "3",
                "--out", str(tmp_path / "eval")]) == 0
    plain, ev = tmp_path / "plain", tmp_path / "eval"
    for m in ("idqn", "kt-hybrid"):
        assert np.array_equal(np.load(plain / "outcomes" / f"{m}.npy"), np.load(ev / "outcomes" / f"{m}.npy"))
    assert pq.read_table(plain / "metrics.parquet").equals(pq.read_table(ev / "metrics.parquet"))
    s_plain = json.loads((plain / "summary.json").read_text())["methods"]
    s_eval = json.loads((ev / "summary.json").read_text())["methods"]
    for m, entry in s_plain.items():
        assert {k: s_eval[m][k] for k in entry if k != "per_seed"} == {k: v for k, v in entry.items() if k != "per_seed"}
    # The evaluation rows are the engine's evaluations after episodes 4, 8 and 12 (inside blocks and at the end).
    rows = pq.read_table(ev / "eval.parquet")
    assert rows.num_rows == 2 * 2 * 3
    _, evals, _ = _trace("kt-hybrid", 12, {4, 8, 12}, switch=1, m=3)
    kt = [r for r in rows.to_pylist() if r["method"] == "kt-hybrid"]
    assert [(r["after_episodes"], r["block"], r["seed"]) for r in kt] == [
        (4, 0, 3), (4, 0, 4), (8, 1, 3), (8, 1, 4), (12, 2, 3), (12, 2, 4)]
    for k, r in enumerate(kt):
        assert r["eval_success"] == pytest.approx((evals[2 * (k // 2)][k % 2] == 1).mean())
    final = [r["eval_success"] for r in kt if r["after_episodes"] == 12]
    assert s_eval["kt-hybrid"]["eval_success_final"] == pytest.approx(np.mean(final))
    assert s_eval["kt-hybrid"]["per_seed"]["eval_success_final"] == pytest.approx(final)
    assert s_eval["kt-hybrid"]["eval_curve"]["after_episodes"] == [4, 8, 12]
    assert (ev / "eval.png").stat().st_size > 0
    capsys.readouterr()
    assert kth(["report", str(ev), "--baseline", "idqn", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert "eval_success_final" in doc["scenarios"]["3a5m"]["paired"]["kt-hybrid"]


@pytest.mark.slow
def test_run_evaluation_equals_the_engines(tmp_path):
    """Real processes: ``kth run`` with evaluation plays the engine's training and evaluation episodes."""
    from test_runtime import engine, kth_run

    proc = kth_run(tmp_path, "kt-hybrid", 8, 5, "--switch-episode", "4", "--eval-every", "3",
                   "--eval-episodes", "2", cli=False)
    assert proc.returncode == 0, proc.stderr
    ep = np.load(tmp_path / "episodes.npz")
    outcomes, messages = engine("kt-hybrid", 8, 5, 4)
    assert np.array_equal(ep["outcomes"], outcomes) and np.array_equal(ep["messages"], messages)
    _, evals, _ = _trace("kt-hybrid", 8, {3, 6}, seeds=(5,), switch=4)
    assert ep["eval_after"].tolist() == [3, 6]
    assert np.array_equal(ep["eval_outcomes"], np.stack([evals[0][0], evals[2][0]]))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["rejected_messages"] == {} and summary["advice_timeouts"] == 0
    assert summary["eval"]["after_episodes"] == [3, 6]
    assert summary["eval_success_final"] == pytest.approx((evals[2][0] == 1).mean())
    env = summary["environment_messages"]["env_server"]
    assert env["eval_obs_tx"] == env["eval_act_rx"] > 0  # one answer to every evaluation observation
    assert pq.read_table(tmp_path / "eval.parquet").column("after_episodes").to_pylist() == [3, 6]
