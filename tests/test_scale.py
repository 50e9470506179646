"""``kth scale``: slopes, bad input, and one small real sweep over n counted from the MCAP records."""

from __future__ import annotations

import json

import pytest

from launch.commands import scale as cmd_scale


def test_slope_of_power_laws():
    ns = [3, 5, 10, 15]
    assert cmd_scale.slope(ns, [4.0 * n for n in ns]) == pytest.approx(1.0)
    assert cmd_scale.slope(ns, [0.5 * n * (n - 1) for n in ns]) == pytest.approx(2.0, abs=0.35)
    assert cmd_scale.slope(ns, [0.0, 0.0, 0.0, 7.0]) is None  # zero counts have no logarithm
    assert cmd_scale.slope([3], [1.0]) is None


@pytest.mark.parametrize("argv,needle", [
    (["--method", "metl-es", "--n", "3,4", "--episodes", "1"], "n must be among"),
    (["--method", "qmix", "--n", "3", "--episodes", "1"], "unknown method"),
    (["--method", "etl", "--n", "3", "--episodes", "0"], "--episodes"),
    (["--method", "etl", "--n", "three", "--episodes", "1"], "comma-separated"),
])
def test_bad_input_fails_before_any_run(tmp_path, capsys, argv, needle):
    from launch.cli import main

    assert main(["scale", *argv, "--out", str(tmp_path / "s")]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "s" / "runs").exists()


@pytest.mark.slow
def test_a_small_scale_sweep_counts_from_the_records(tmp_path, capsys):
    from launch.cli import main

    out = tmp_path / "scale"
    assert main(["scale", "--method", "metl-es", "--n", "3,5", "--episodes", "1", "--out", str(out)]) == 0
    res = json.loads((out / "scale.json").read_text())
    assert [(r["method"], r["n"], r["scenario"]) for r in res["rows"]] == [("metl-es", 3, "3a5m"), ("metl-es", 5, "5a10m")]
    for r in res["rows"]:
        assert r["record_complete"] and r["matches_summary"]
        summary = json.loads((out / "runs" / f"{r['scenario']}-metl-es" / "summary.json").read_text())
        assert r["sent"] == summary["transfer_messages"] and r["env_steps"] == summary["env_steps"]
        assert r["agent_steps"] == summary["agent_steps"]
    assert res["slopes"]["metl-es"]["per_episode"]["experience"] is not None
    md = (out / "scale.md").read_text()
    assert "| metl-es | 5 | 5a10m |" in md and "predicted" in md
    assert (out / "scale.png").stat().st_size > 0
    # a second call reuses the complete runs
    capsys.readouterr()
    assert main(["scale", "--method", "metl-es", "--n", "3,5", "--episodes", "1", "--out", str(out)]) == 0
    assert "(reused)" in capsys.readouterr().err
