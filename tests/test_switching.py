"""KT-Hybrid's automatic switch (--switch-episode auto, agent_node/switching.py): the rules on hand-computed
sequences, the sweep's record of every agent's switch, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import pyarrow.parquet as pq

from agent_node import switching
from agent_node.config import LearnerConfig, TransferConfig
from agent_node.learner import BatchedLearner
from agent_node.methods import make_method
from launch.cli import main as kth
from launch.sweep.config import SweepConfig
from launch.sweep.runner import prepare_dir, run_sweep


def _switch_after(rule: str, successes: list[int], **options) -> int:
    """The switch episode a one-row learner gets from ``successes`` (0/1 per episode), -1 if none."""
    tc = TransferConfig(switch_rule=rule, **options)
    lr = BatchedLearner(LearnerConfig(), tc, 4, np.array([0]), np.array([0]), 3,
                        switch_rule=switching.SWITCH_RULES[rule])
    for episode, x in enumerate(successes):
        lr.successes += x
        switching.end_episode(switching.SWITCH_RULES[rule], lr, episode)
    return int(switching.switch_episodes(lr.rule_state)[0])


def test_page_hinkley_switches_when_the_cumulated_rise_passes_lambda():
    # delta 0: m = 0, 0, 2/3, 2/3 + 1/2, 7/6 + 2/5 = 1.567 at the fifth episode (index 4), above lambda 1.5
    assert _switch_after("page-hinkley", [0, 0, 1, 1, 1, 1], switch_delta=0.0, switch_lambda=1.5) == 5
    assert _switch_after("page-hinkley", [0, 0, 1, 1, 1, 1], switch_delta=0.0, switch_lambda=1.6) == 6
    # delta eats the rise: each success adds 1 - mean - 0.5, at most 0.5; four of them stay below 2
    assert _switch_after("page-hinkley", [0, 0, 1, 1, 1, 1], switch_delta=0.5, switch_lambda=1.5) == -1
    assert _switch_after("page-hinkley", [0] * 50, switch_delta=0.0, switch_lambda=0.1) == -1


def test_plateau_switches_after_the_first_window_that_does_not_rise():
    # windows of 2: rates 0.5, 1.0 (a rise), 0.5 (none): the switch follows the sixth episode
    assert _switch_after("plateau", [0, 1, 1, 1, 1, 0, 1, 1], switch_window=2, switch_gain=0.01) == 6
    # 0.5 then 0.5: no rise of 0.01 at the end of the second window
    assert _switch_after("plateau", [1, 0, 0, 1], switch_window=2, switch_gain=0.01) == 4
    # a gain of -1: every window counts as a rise
    assert _switch_after("plateau", [1, 0] * 10, switch_window=2, switch_gain=-1.0) == -1


def test_a_switched_agent_stays_boosting_and_its_episode_is_kept():
    tc = TransferConfig(switch_lambda=0.4)
    method = make_method("kt-hybrid", 10, "auto", tc)
    lr = BatchedLearner(LearnerConfig(), tc, 4, np.array([0, 0]), np.array([0, 1]), 2, switch_rule=method.rule)
    for e in range(4):
        lr.successes[0] += e == 1  # row 0 fails, then succeeds: m = 1 - 1/2 - 0.005 = 0.495 > 0.4 after episode 1
        switching.end_episode(method.rule, lr, e)
    assert switching.switch_episodes(lr.rule_state).tolist() == [2, -1]
    assert method.boosting(lr.rule_state, 1, 2).tolist() == [False, False]
    assert method.boosting(lr.rule_state, 3, 2).tolist() == [True, False]
    phase = method.episode_phase(lr.rule_state, 3)
    assert phase.advice_rows.tolist() == [True, False] and phase.share_rows.tolist() == [False, True]
    assert method.episode_phase(lr.rule_state, 1) is method.phases[0]  # no row switched yet: the one phase


@pytest.mark.slow
def test_sweep_records_each_agents_switch_the_same_over_workers_and_a_resume(tmp_path):
    cfg = SweepConfig(methods=["kt-hybrid"], seeds=2, episodes=40, block=10, switch_episode="auto",
                      transfer={"switch_lambda": 0.5})
    cfg.validate()
    whole, pieces = tmp_path / "whole", tmp_path / "pieces"
    prepare_dir(whole, cfg, force=False)
    run_sweep(whole, cfg, progress=False)
    prepare_dir(pieces, cfg, force=False)
    run_sweep(pieces, cfg, progress=False, workers=2, until=20)  # checkpointed after episode 19, then resumed
    run_sweep(pieces, cfg, progress=False)
    got = [json.loads((d / "summary.json").read_text())["methods"]["kt-hybrid"]["switch_episodes"]
           for d in (whole, pieces)]
    assert got[0] == got[1]
    found = [e for row in got[0].values() for e in row]
    assert len(found) == 6 and all(e is None or 0 < e < 40 for e in found) and len(set(found)) > 1
    assert np.array_equal(np.load(whole / "outcomes" / "kt-hybrid.npy"), np.load(pieces / "outcomes" / "kt-hybrid.npy"))
    report = tmp_path / "report.md"
    assert kth(["report", str(whole), "--out", str(report)]) == 0
    assert "### Switch episodes" in report.read_text() and "kt-hybrid" in report.read_text()

    # beside a fixed E: rows named by E, and every agent's switch drawn under the auto curve
    fixed = tmp_path / "fixed"
    cfg_e = SweepConfig(methods=["kt-hybrid"], seeds=2, episodes=40, block=10, switch_episode=4)
    prepare_dir(fixed, cfg_e, force=False)
    run_sweep(fixed, cfg_e, progress=False)
    from launch.report.load import auto_switches, curve_switches
    from launch.sweep import plots

    auto_row = "kt-hybrid [reference, E = auto]"
    drawn = curve_switches([fixed, whole], auto_switches([fixed, whole]))
    assert drawn == {auto_row: sorted(e for e in found if e is not None)}
    assert kth(["report", str(fixed), str(whole), "--out", str(report), "--plots", str(tmp_path / "plots")]) == 0
    assert "kt-hybrid [reference, E = 4]" in report.read_text() and auto_row in report.read_text()
    table = pq.read_table(tmp_path / "plots" / "metrics.parquet")
    shown = plots.plot_sweep(table, tmp_path / "plots", "test", switches=drawn)
    median = int(np.median([e for e in found if e is not None]))
    assert shown["success.png"]["labels"][-1] == f"{auto_row}: switch of each agent (median {median:,})"


@pytest.mark.parametrize("argv,needle", [
    (("--methods", "idqn,etl", "--switch-episode", "auto"), "--switch-episode applies to a method with a phase switch"),
    (("--methods", "kt-hybrid", "--switch-lambda", "5"), "--switch-lambda applies to --switch-episode auto"),
    (("--methods", "kt-hybrid", "--switch-episode", "12", "--switch-rule", "plateau"),
     "--switch-rule applies to --switch-episode auto"),
    (("--methods", "idqn", "--switch-episode", "auto", "--switch-window", "5"), "applies to"),
    (("--methods", "kt-hybrid", "--switch-episode", "soon"), "expected an episode number or 'auto'"),
])
def test_bad_auto_input_fails_in_one_line_before_work(tmp_path, capsys, argv, needle):
    out = tmp_path / "sw"
    try:
        code = kth(["sweep", "--seeds", "2", "--episodes", "12", "--block", "4", "--no-progress", "--out", str(out),
                    *argv])
    except SystemExit as exc:  # argparse's own error (a value its type rejects)
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert needle in err[-1] and (len(err) == 1 or err[0].startswith("usage:"))  # one line (argparse's after usage)
    assert not out.exists()
