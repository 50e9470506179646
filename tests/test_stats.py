"""launch/sweep/stats.py and ``kth report``'s statistics, against values computed by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from launch.cli import main as kth
from launch.sweep import stats
from launch.sweep.metrics import block_table, summarize

# Student t quantiles t(0.975, df) from a printed table.
T975 = {1: 12.7062, 2: 4.3027, 3: 3.1824}


def test_iqm_is_the_mean_of_the_middle_half():
    assert stats.iqm(np.arange(1, 9)) == pytest.approx((3 + 4 + 5 + 6) / 4)
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)  # the outlier is trimmed
    assert stats.iqm([5, 1, 3]) == pytest.approx(3.0)  # 0.25 * 3 rounds down to no value trimmed


def test_mean_ci_is_the_t_interval():
    # [1, 2, 3, 4]: mean 2.5, s = sqrt(5 / 3) = 1.29099, s / sqrt(4) = 0.645497; t(0.975, 3) = 3.1824
    half = T975[3] * 0.645497
    assert stats.mean_ci95([1, 2, 3, 4]) == pytest.approx([2.5 - half, 2.5 + half], abs=1e-4)
    assert stats.mean_ci95([0.3]) is None
    assert stats.mean_ci95([0.4, 0.4, 0.4]) == pytest.approx([0.4, 0.4])
    grid = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0], [4.0, 1.0]])
    mean, lo, hi = stats.mean_ci95_columns(grid)
    assert mean.tolist() == [2.5, 0.5]
    assert [lo[0], hi[0]] == pytest.approx(stats.mean_ci95(grid[:, 0]))
    assert [lo[1], hi[1]] == pytest.approx(stats.mean_ci95(grid[:, 1]))


def test_holm_by_hand():
    # m = 4, sorted 0.01, 0.03, 0.04, 0.5: 4 x 0.01 = 0.04; 3 x 0.03 = 0.09; 2 x 0.04 = 0.08 -> 0.09 (monotone);
    # 1 x 0.5 = 0.5; given back in the order given; a product above 1 is 1
    assert stats.holm([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert stats.holm([0.6, 0.2]) == pytest.approx([0.6, 0.4])  # 2 x 0.2; max(0.4, 1 x 0.6)
    assert stats.holm([0.6, 0.7, 0.9]) == [1.0, 1.0, 1.0]  # 3 x 0.6 and 2 x 0.7 capped at 1
    assert stats.holm([0.02]) == [0.02]


def test_paired_by_seed_by_hand():
    x, seeds_x = [0.5, 0.6, 0.7], [0, 1, 2]
    y, seeds_y = [0.55, 0.5, 0.6], [2, 0, 1]  # the baseline's seeds in another order
    p = stats.paired(x, seeds_x, y, seeds_y)
    # by seed: differences 0.5 - 0.5, 0.6 - 0.6, 0.7 - 0.55 = [0, 0, 0.15]
    assert p["mean_diff"] == pytest.approx(0.05)
    assert (p["wins"], p["losses"], p["seeds"]) == (1, 0, 3)
    # s = sqrt((0.05^2 + 0.05^2 + 0.1^2) / 2) = 0.0866025, / sqrt(3) = 0.05; t(0.975, 2) = 4.3027
    assert p["diff_ci95"] == pytest.approx([0.05 - T975[2] * 0.05, 0.05 + T975[2] * 0.05], abs=1e-4)
    # all 9 pairs: x = 0.5 beats none and ties 0.5 (1/2); 0.6 beats 0.5, 0.55 and ties 0.6 (5/2); 0.7 beats all (3)
    assert p["prob_improvement"] == pytest.approx(6 / 9)
    # paired t = 0.05 / 0.05 = 1 on 2 degrees of freedom; the t(2) CDF is 1/2 + t / (2 sqrt(t^2 + 2)):
    # p = 2 (1 - (1/2 + 1 / (2 sqrt 3))) = 1 - 1 / sqrt 3
    assert p["p_value"] == pytest.approx(1 - 1 / math.sqrt(3))
    assert stats.paired([0.5, 0.6], [0, 1], [0.4, 0.5], [0, 1])["p_value"] is None  # equal differences
    with pytest.raises(stats.PairingError, match="seeds differ"):
        stats.paired(x, seeds_x, y, [0, 1, 3])


def test_bootstrap_is_fixed_and_stratified():
    rng = np.random.default_rng(7)
    x = rng.random(10)
    a, b = stats.iqm_ci95(x), stats.iqm_ci95(x)
    assert a == b and a[0] < stats.iqm(x) < a[1] and x.min() <= a[0] and a[1] <= x.max()
    assert stats.iqm_ci95(np.full(6, 0.25)) == [0.25, 0.25]
    assert stats.iqm_ci95([0.5]) is None
    # Stratified: resampling within each scenario keeps four 0s and four 1s in every resample, whose IQM
    # (the middle four of 0 0 0 0 1 1 1 1) is always 0.5. A bootstrap over the pooled runs would vary.
    s = stats.stratified_iqm([[0, 0, 0, 0], [1, 1, 1, 1]])
    assert s == {"iqm": 0.5, "iqm_ci95": [0.5, 0.5], "runs": 8, "scenarios": 2}
    mixed = stats.stratified_iqm([[0, 0.2, 0.4, 0.6], [0.3, 0.5, 0.7, 0.9]])
    # pooled and sorted: 0 .2 .3 .4 .5 .6 .7 .9 -> middle four .3 .4 .5 .6
    assert mixed["iqm"] == pytest.approx(0.45)
    assert mixed == stats.stratified_iqm([[0, 0.2, 0.4, 0.6], [0.3, 0.5, 0.7, 0.9]])
    assert mixed["iqm_ci95"][0] < 0.45 < mixed["iqm_ci95"][1]


def test_summary_has_the_intervals():
    # seed 0 succeeds 3 of 4 agent-episodes, seed 1 1 of 4 (as tests/test_sweep.py's hand case)
    outcomes = np.array([[[1, 2], [1, 1]], [[4, 3], [1, 4]]], dtype=np.int8)
    zeros = np.zeros((2, 2, 3), np.int64)
    t = block_table("m", np.array([0, 1]), 0, 0, outcomes, zeros, zeros[..., 0], zeros[..., 0])
    s = summarize(t, n_episodes=2)["m"]
    # mean 0.5, s = 0.353553, / sqrt(2) = 0.25; t(0.975, 1) = 12.7062
    assert s["success_ci95"] == pytest.approx([0.5 - T975[1] * 0.25, 0.5 + T975[1] * 0.25], abs=1e-4)
    assert s["success_iqm"] == pytest.approx(0.5)
    # one block: the final window is the whole block (blocks are the unit of the final window)
    assert s["per_seed"] == {"seed": [0, 1], "success": [0.75, 0.25], "final_success": [0.75, 0.25]}
    assert s["final_success_ci95"] == s["success_ci95"]
    assert s["success_iqm_ci95"] == stats.iqm_ci95([0.75, 0.25])


def _summary_dir(path, scenario: str, methods: dict[str, tuple[list[int], list[float]]], readings: dict | None = None):
    """A sweep dir with a hand-made summary.json: method -> (seeds, per-seed success); ``readings`` off the defaults."""
    path.mkdir()
    entries = {}
    for name, (seeds, success) in methods.items():
        entries[name] = {"seeds": len(seeds), "episodes": 10, "success_mean": float(np.mean(success)),
                         "success_std": float(np.std(success, ddof=1)), "final_success_mean": float(np.mean(success)),
                         **stats.describe(success, "success"),
                         "per_seed": {"seed": seeds, "success": success, "final_success": success}}
    summary = {"scenario": scenario, "methods": entries}
    if readings is not None:
        from agent_node.config import LearnerConfig, TransferConfig
        from agent_node.config import readings as default_readings
        from env_server.mnt_core import scenario_config

        summary["readings"] = default_readings(scenario_config(scenario), LearnerConfig(), TransferConfig()) | readings
    (path / "summary.json").write_text(json.dumps(summary))
    return str(path)


def test_report_baseline_and_across_scenarios(tmp_path, capsys):
    a = _summary_dir(tmp_path / "a", "3a5m", {"idqn": ([0, 1, 2], [0.55, 0.5, 0.6][::-1]),
                                               "etl": ([2, 1, 0], [0.7, 0.6, 0.5])})
    b = _summary_dir(tmp_path / "b", "5a10m", {"idqn": ([0, 1], [0.2, 0.4]), "etl": ([0, 1], [0.3, 0.3])})
    assert kth(["report", a, b, "--baseline", "idqn", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    p = doc["scenarios"]["3a5m"]["paired"]["etl"]["success"]
    # idqn by seed: 0 -> 0.6, 1 -> 0.5, 2 -> 0.55; etl: 0 -> 0.5, 1 -> 0.6, 2 -> 0.7: differences -0.1, 0.1, 0.15
    assert p["mean_diff"] == pytest.approx(0.05) and (p["wins"], p["losses"]) == (2, 1)
    q = doc["scenarios"]["5a10m"]["paired"]["etl"]["success"]
    assert q["mean_diff"] == pytest.approx(0.0) and (q["wins"], q["losses"]) == (1, 1)
    assert q["prob_improvement"] == pytest.approx(0.5)  # 0.3 vs 0.2 wins, vs 0.4 loses, twice
    across = doc["across_scenarios"]["etl"]["success"]
    assert across["runs"] == 5 and across["iqm"] == pytest.approx(stats.iqm([0.7, 0.6, 0.5, 0.3, 0.3]))
    assert doc["statistics"]["bootstrap_seed"] == stats.BOOTSTRAP_SEED
    assert kth(["report", a, b, "--baseline", "idqn"]) == 0
    text = capsys.readouterr().out
    # P(improvement) on 3a5m: 0.7 beats 3; 0.6 beats 2, ties 1; 0.5 ties 1: 6 of 9
    assert "| etl | +5.00 [" in text and "| 2/3 | 0.67 |" in text
    assert "Across 2 scenarios" in text and "| etl | 5 |" in text


def test_report_bad_baseline_is_one_line_exit_2(tmp_path, capsys):
    a = _summary_dir(tmp_path / "a", "3a5m", {"idqn": ([0, 1], [0.5, 0.6]), "etl": ([1, 2], [0.7, 0.6])})
    assert kth(["report", a, "--baseline", "idqn"]) == 2
    err = capsys.readouterr().err
    assert "etl against idqn: the seeds differ" in err and err.count("\n") == 1
    assert kth(["report", a, "--baseline", "metl-es"]) == 2
    assert "--baseline metl-es is not among the methods of 3a5m" in capsys.readouterr().err


def test_report_against_a_reference_dir_pairs_the_same_method(tmp_path, capsys):
    """A readings study: each dir's method against the same method of the defaults' dir, paired by seed."""
    ref = _summary_dir(tmp_path / "ref", "3a5m", {"kt-hybrid": ([0, 1, 2], [0.4, 0.5, 0.6]),
                                                  "etl": ([0, 1, 2], [0.5, 0.5, 0.5])})
    reading = _summary_dir(tmp_path / "replay", "3a5m", {"kt-hybrid": ([2, 0, 1], [0.5, 0.6, 0.6])})
    assert kth(["report", reading, "--against", ref, "--json"]) == 0
    p = json.loads(capsys.readouterr().out)["against"]["dirs"][reading]["kt-hybrid"]["success"]
    # by seed: 0 -> 0.6 - 0.4, 1 -> 0.6 - 0.5, 2 -> 0.5 - 0.6: differences 0.2, 0.1, -0.1
    assert p["mean_diff"] == pytest.approx(0.2 / 3) and (p["wins"], p["losses"]) == (2, 1)
    assert p["diff_ci95"] == pytest.approx(stats.mean_ci95([0.2, 0.1, -0.1]))
    assert kth(["report", reading, "--against", ref]) == 0
    assert f"| {reading} | kt-hybrid | +6.67 [" in capsys.readouterr().out
    other = _summary_dir(tmp_path / "other", "3a5m", {"idqn": ([0, 1, 2], [0.5, 0.5, 0.5])})
    assert kth(["report", other, "--against", ref]) == 2
    err = capsys.readouterr().err
    assert "holds no 3a5m/idqn to pair" in err and err.count("\n") == 1


def test_report_names_one_method_of_several_readings_by_the_readings(tmp_path, capsys):
    """The default set's dir and a reading's dir in one report: a row per reading set (inferred from the readings
    where none is recorded), the reference not paired with itself."""
    ref = _summary_dir(tmp_path / "ref", "3a5m", {"kt-hybrid": ([0, 1], [0.4, 0.5]), "idqn": ([0, 1], [0.5, 0.5])}, {})
    reading = _summary_dir(tmp_path / "replay", "3a5m", {"kt-hybrid": ([0, 1], [0.6, 0.6])},
                           {"boost_learning": "replay"})
    assert kth(["report", reading, ref, "--against", ref, "--baseline", "idqn", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["scenarios"]["3a5m"]["paired"]) == {"kt-hybrid [sparse-combination]", "kt-hybrid [reference]"}
    # against idqn by seed: replay 0.6 - 0.5, 0.6 - 0.5; defaults 0.4 - 0.5, 0.5 - 0.5
    assert doc["scenarios"]["3a5m"]["paired"]["kt-hybrid [sparse-combination]"]["success"]["mean_diff"] == \
        pytest.approx(0.1)
    assert doc["scenarios"]["3a5m"]["paired"]["kt-hybrid [reference]"]["success"]["mean_diff"] == pytest.approx(-0.05)
    assert list(doc["against"]["dirs"]) == [reading]
    twin = _summary_dir(tmp_path / "twin", "3a5m", {"kt-hybrid": ([0, 1], [0.6, 0.6])}, {})
    assert kth(["report", twin, ref, "--json"]) == 0  # the same readings: the dirs name the rows
    assert set(json.loads(capsys.readouterr().out)["scenarios"]["3a5m"]["methods"]) == {f"kt-hybrid [{twin}]",
                                                                            f"kt-hybrid [{ref}]", "idqn"}
