"""``kth grid``: cells are normal sweep dirs, any sweep option is a grid key, bad grids stop before any work."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launch.cli import main as kth
from launch.commands.grid import load_cells
from launch.reading_sets import beyond, resolved
from launch.sweep.config import SweepConfig

ROOT = Path(__file__).resolve().parents[1]

GRID = """
scenarios = ["3a5m"]
methods = ["idqn", "etl"]
seed-ranges = ["3-4", "5-5"]
[options]
episodes = 6
block = 3
[readings.base]
[readings.fast]
lr = 0.1
no-agent-sonar = true
target_sync = 7
"""


def _grid(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(text)
    return path


def test_every_cell_is_the_sweep_its_options_say(tmp_path):
    cells = load_cells(_grid(tmp_path, GRID), tmp_path / "out")
    assert [c.name for c in cells] == [f"3a5m/{r}/{m}/seeds-{s}" for r in ("base", "fast") for m in ("idqn", "etl")
                                       for s in ("3-4", "5-5")]
    fast = cells[4].cfg
    assert (fast.methods, fast.seed, fast.seeds, fast.episodes, fast.block) == (["idqn"], 3, 2, 6, 3)
    # beyond the default reading set's values, which every config writes out
    assert beyond("reference", fast.learner) == {"lr": 0.1, "target_sync": 7}
    assert beyond("reference", fast.env_overrides) == {"agent_sonar": False}
    assert beyond("reference", cells[0].cfg.learner) == {} and beyond("reference", cells[0].cfg.env_overrides) == {}


def test_a_reading_may_run_its_own_methods(tmp_path):
    cells = load_cells(_grid(tmp_path, GRID.replace("[readings.fast]", '[readings.fast]\nmethods = ["etl"]')),
                       tmp_path / "out")
    assert [c.name for c in cells] == [f"3a5m/base/{m}/seeds-{s}" for m in ("idqn", "etl") for s in ("3-4", "5-5")] \
        + ["3a5m/fast/etl/seeds-3-4", "3a5m/fast/etl/seeds-5-5"]
    assert beyond("reference", cells[-1].cfg.learner) == {"lr": 0.1, "target_sync": 7}


@pytest.mark.parametrize("text, message", [
    ("colour = 1\n" + GRID, "unknown key 'colour'"),
    (GRID + "colour = 1\n", "readings.fast: unknown option 'colour'"),
    (GRID.replace("lr = 0.1", "learning-rate = 0.1"), "readings.fast: unknown option 'learning-rate'"),
    (GRID.replace("lr = 0.1", "workers = 2"), "readings.fast: unknown option 'workers'"),
    (GRID.replace('"etl"]', '"etl", "qmix"]'), "unknown method 'qmix'"),
    (GRID.replace('["3a5m"]', '["3a5m", "4a4m"]'), "unknown scenario '4a4m'"),
    (GRID.replace('"5-5"]', '"4-6"]'), "seed-ranges 3-4 and 4-6 overlap"),
    (GRID.replace("lr = 0.1", "lr = 'fast'"), "argument --lr: invalid float value: 'fast'"),
    (GRID.replace("[options]", 'dir = "{scenario}/{methods}"\n[options]'), "would both write"),
    (GRID.replace("[readings.fast]", "[readings.fast]\nmethods = 'etl'"), "readings.fast.methods must be a non-empty"),
])
def test_a_bad_grid_is_a_one_line_error_before_any_work(tmp_path, capsys, text, message):
    out = tmp_path / "out"
    assert kth(["grid", str(_grid(tmp_path, text)), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("kth grid: error:") and message in err, err
    assert not out.exists()


def test_a_ray_address_that_does_not_answer_stops_the_grid_before_any_work(tmp_path):
    pytest.importorskip("ray")
    from protocol.session import free_port

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "launch", "grid", str(_grid(tmp_path, GRID)), "--out", str(out),
                        "--ray", f"127.0.0.1:{free_port()}"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no Ray cluster answers" in r.stderr, r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_grid_cells_equal_their_sweeps_the_report_merges_seed_ranges_and_a_rerun_skips(tmp_path, capsys):
    grid = _grid(tmp_path, GRID.replace('methods = ["idqn", "etl"]', 'methods = ["etl"]')
                 .replace("[readings.base]\n", ""))
    out = tmp_path / "out"
    assert kth(["grid", str(grid), "--out", str(out), "--no-progress"]) == 0
    report = capsys.readouterr().out
    assert "## fast" in report and "Seeds: 3;" in report  # the two seed ranges of the cell, merged
    assert (out / "report.md").read_text().strip() == report.strip()
    alone = tmp_path / "alone"
    assert kth(["sweep", "--scenario", "3a5m", "--methods", "etl", "--seed", "5", "--seeds", "1", "--episodes", "6",
                "--block", "3", "--lr", "0.1", "--no-agent-sonar", "--target-sync", "7", "--workers", "1",
                "--no-progress", "--out", str(alone)]) == 0
    cell = out / "3a5m" / "fast" / "etl" / "seeds-5-5"
    np.testing.assert_array_equal(np.load(cell / "outcomes" / "etl.npy"), np.load(alone / "outcomes" / "etl.npy"))
    assert json.loads((cell / "config.json").read_text())["config"] == \
        json.loads((alone / "config.json").read_text())["config"]
    assert json.loads((cell / "summary.json").read_text())["backend"]["etl"]["backend"] == "processes"
    capsys.readouterr()
    assert kth(["grid", str(grid), "--out", str(out), "--no-progress"]) == 0
    assert "2 sweeps (2 complete)" in capsys.readouterr().err


def test_the_published_screening_grid_is_the_study_it_says(tmp_path):
    """docs/results/screening/grid.toml: every reading of the screening with the methods it changes, seeds 0-9,
    E = 500, evaluation, each one reading off the set 'immediate'."""
    cells = load_cells(ROOT / "docs/results/screening/grid.toml", tmp_path / "out")
    readings = {c.reading: c.cfg for c in cells}
    four = ["idqn", "metl-es", "etl", "kt-hybrid"]
    assert {r: cfg.methods for r, cfg in readings.items()} == {
        "immediate": four, "boost-replay": ["kt-hybrid"], "boost-window": ["kt-hybrid"],
        "boost-lr-0.05": ["kt-hybrid"], "boost-advice-off": ["kt-hybrid"], "tau-episodes": ["metl-es", "kt-hybrid"],
        "collision-reference": four, "ask-0.5": ["etl", "kt-hybrid"], "sparse": four,
        "combination-dense": four, "combination-sparse": four}
    for cfg in readings.values():
        assert (cfg.seed, cfg.seeds, cfg.episodes, cfg.switch_episode) == (0, 10, 5000, 500)
        assert (cfg.eval_every, cfg.eval_episodes) == (500, 100)
    base = resolved("immediate")
    assert readings["immediate"].readings() == base
    assert readings["boost-lr-0.05"].readings() == base | {"boost_lr": 0.05}
    assert readings["sparse"].readings() == base | {"reward_mode": "sparse", "gamma": 0.9}
    assert _is_the_sparse_combination(readings["combination-sparse"])


def _is_the_sparse_combination(cfg) -> bool:
    return cfg.readings() == resolved("sparse-combination", cfg.scenario)


def test_the_published_study_grids_carry_the_sparse_combination(tmp_path):
    """docs/results/{headline,scenarios,e-sensitivity}/grid.toml: the study's cells, on fresh seeds."""
    four = ["idqn", "metl-es", "etl", "kt-hybrid"]
    head = {c.reading: c.cfg for c in load_cells(ROOT / "docs/results/headline/grid.toml", tmp_path / "h")}
    assert set(head) == {"immediate", "sparse-combination"} and _is_the_sparse_combination(head["sparse-combination"])
    assert head["immediate"].readings() == resolved("immediate")
    for cfg in head.values():
        assert (cfg.methods, cfg.seed, cfg.seeds, cfg.episodes, cfg.switch_episode) == (four, 10, 30, 20000, 2000)
    other = load_cells(ROOT / "docs/results/scenarios/grid.toml", tmp_path / "s")
    assert {(c.scenario, c.reading) for c in other} == {(s, r) for s in ("5a10m", "10a5m", "15a3m")
                                                        for r in ("immediate", "sparse-combination")}
    assert all((c.cfg.seed, c.cfg.seeds, c.cfg.episodes, c.cfg.switch_episode) == (10, 10, 10000, 1000) for c in other)
    e = {c.reading: c.cfg for c in load_cells(ROOT / "docs/results/e-sensitivity/grid.toml", tmp_path / "e")}
    assert {r: cfg.switch_episode for r, cfg in e.items()} == {"E-250": 250, "E-500": 500, "E-1000": 1000,
                                                              "E-2500": 2500}
    assert all(_is_the_sparse_combination(cfg) and cfg.episodes == 5000 for cfg in e.values())


GRIDS = sorted((ROOT / "docs/results").glob("*/*.toml"))


@pytest.mark.parametrize("grid", GRIDS, ids=[str(g.relative_to(ROOT / "docs/results")) for g in GRIDS])
def test_every_published_cell_is_the_config_of_its_grid(grid, tmp_path):
    """The config.json (and readings) in each published dir is what its grid file's cell gives today."""
    cells = load_cells(grid, tmp_path)
    published = [c for c in cells if (grid.parent / c.name / "config.json").exists()]
    assert published
    for c in published:
        saved = json.loads((grid.parent / c.name / "config.json").read_text())
        again = SweepConfig.from_json(saved["config"])  # fields added since (at their defaults) included
        assert c.cfg.to_json() == again.to_json(), c.name
        got = c.cfg.readings()  # with the readings of rules registered since (SUPER's), at their defaults
        assert {k: got[k] for k in saved["readings"]} == saved["readings"], c.name
        assert {k: got[k] for k in got.keys() - saved["readings"]} == {k: v for k, v in again.readings().items()
                                                                      if k not in saved["readings"]}
        assert set(got) - set(saved["readings"]) <= {"super_bandwidth", "super_window"}, c.name
