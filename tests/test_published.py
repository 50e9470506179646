"""Every published sweep result in docs/results re-computes exactly from the code.

For each committed sweep dir (a ``config.json`` of ``kth sweep`` beside a ``metrics.parquet``), the
same config is run again for the first two seeds and the first block (seeds and learners are
independent, so a sweep of fewer seeds gives the same rows for them), and every column of those
``metrics.parquet`` rows, the transfer counts included, must be equal.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from launch.sweep import metrics
from launch.sweep.config import SweepConfig
from launch.sweep.runner import prepare_dir, run_sweep

ROOT = Path(__file__).resolve().parents[1]
PUBLISHED = sorted(p.parent for p in (ROOT / "docs/results").rglob("config.json")
                   if (p.parent / "metrics.parquet").exists() and "config" in json.loads(p.read_text()))
BLOCKS = 1  # the first block of every method: the suite re-runs 24 cells
SEEDS = 2


def _first_rows(table, seeds: list[int], blocks: int):
    t = table.filter(pc.and_(pc.is_in(table["seed"], value_set=pa.array(seeds)),
                             pc.less(table["block"], blocks)))
    return t.sort_by([("method", "ascending"), ("seed", "ascending"), ("block", "ascending")])


@pytest.mark.slow
@pytest.mark.parametrize("cell", PUBLISHED, ids=[str(p.relative_to(ROOT / "docs/results")) for p in PUBLISHED])
def test_published_rows_recompute_exactly(cell, tmp_path):
    cfg = SweepConfig.from_json(json.loads((cell / "config.json").read_text())["config"])
    short = replace(cfg, seeds=SEEDS, keep_checkpoints_at=[])
    out = tmp_path / "again"
    prepare_dir(out, short, force=False)
    run_sweep(out, short, progress=False, until=BLOCKS * cfg.block)
    seeds = [int(s) for s in short.seed_list]
    for method in cfg.methods:
        again = metrics.read_stream(out / "metrics" / f"{method}.arrows")
        published = pq.read_table(cell / "metrics.parquet")
        published = published.filter(pc.equal(published["method"], method))
        want, got = _first_rows(published, seeds, BLOCKS), _first_rows(again, seeds, BLOCKS)
        assert want.num_rows == SEEDS * BLOCKS
        assert got.select(want.column_names).equals(want), f"{cell.name}/{method}"


def test_some_results_are_published():
    """The test above has something to check (the screening, at least, is committed)."""
    assert any("screening" in str(p) for p in PUBLISHED)


SCALE = ROOT / "docs/results/scale/scale.json"
#: Every published scaling study: the paper's methods' (``SCALE``) and the studies of methods added later.
SCALES = sorted((ROOT / "docs/results/scale").rglob("scale.json"))


def _published_study(stages: tuple[int, ...], path: Path = SCALE):
    """The published scaling study of ``path``, with only these stages."""
    from launch.scale.study import Study

    res = json.loads(path.read_text())
    study = Study(**{k: tuple(v) if isinstance(v, list) else v for k, v in res["study"].items() if k != "starts"})
    return replace(study, stages=stages)


def _assert_published_windows(study, out: Path, n: int, method: str, path: Path = SCALE) -> None:
    """The engine's count of each of the study's windows of (n, method), every seed, equals the published one."""
    from launch.scale.measure import engine_window

    engine = json.loads(path.read_text())["engine"]
    for k in study.starts.values():
        want = sorted((e["seed"], e["per_episode"]) for e in engine if (e["n"], e["method"], e["k"]) == (n, method, k))
        got = sorted((r["seed"], r["per_episode"]) for r in engine_window(study, out, n, method, k))
        assert len(want) == study.seeds and got == want, (n, method, k)


@pytest.mark.slow
@pytest.mark.parametrize("path", SCALES, ids=[str(p.parent.relative_to(ROOT / "docs/results")) for p in SCALES])
def test_published_scale_engine_counts_of_stage_zero_recompute_exactly(tmp_path, path):
    """The scaling studies' stage-0 windows start from the learners' initial state, so no sweep is needed to count
    them again: n = 2 and 3, every method and seed, every per-episode count equal to the published one."""
    study = _published_study((0,), path)
    for n in (2, 3):
        for method in study.methods:
            _assert_published_windows(study, tmp_path, n, method, path)


def _trained_cases() -> list[tuple[Path, str]]:
    """Per published scaling study, the method whose later windows the suite trains again: one with a switch
    where there is one (both of its phases in the windows), else its first."""
    from agent_node.methods import switching_methods

    out = []
    for path in SCALES:
        methods = json.loads(path.read_text())["study"]["methods"]
        out.append((path, (switching_methods(methods) or methods)[0]))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("path,method", _trained_cases(),
                         ids=[f"{p.parent.relative_to(ROOT / 'docs/results')}-{m}" for p, m in _trained_cases()])
def test_published_scale_engine_counts_of_later_stages_recompute_exactly(tmp_path, path, method):
    """The later stages start from a trained state, so the study's own sweep command trains it again (KT-Hybrid in
    the paper's methods' study: sharing before E, advice after it) at n = 2, from the initial state to the states
    kept before episodes 1,250 and 4,500; both windows' counts, every seed, equal the published ones (and so the
    real runs', which equal them)."""
    import subprocess

    from launch.scale.study import root, sweep_command

    published = json.loads(path.read_text())["study"]["stages"]
    study = _published_study(tuple(p for p in published if p), path)
    subprocess.run(sweep_command(study, tmp_path, 2, method), cwd=root(), check=True, capture_output=True)
    _assert_published_windows(study, tmp_path, 2, method, path)
