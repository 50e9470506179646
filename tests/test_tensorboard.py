"""``--tensorboard DIR`` of ``kth sweep``, ``kth grid`` and ``kth run``: the event files, read back by TensorBoard's
own reader, hold per method (and grid cell) the block scalars of the run's own metrics files."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from env_server.mnt_core import Outcome
from launch.cli import main as kth
from launch.run.progress import RunScalars
from launch.sweep import metrics
from protocol import messages as m

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("experience", "advice_query", "advice_reply")


def _scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of one TensorBoard run dir, by TensorBoard's reader."""
    acc = EventAccumulator(str(run))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _runs(logdir: Path) -> set[str]:
    """The TensorBoard runs under ``logdir`` (dirs holding event files), relative to it."""
    return {str(p.parent.relative_to(logdir)) for p in logdir.rglob("events.out.tfevents.*")}


def _expected(table, method: str) -> dict[str, list[tuple[int, float]]]:
    """The scalars a method's block rows should give: per block the mean over seeds, at the block's end."""
    t = table.to_pydict()
    rows = [i for i, name in enumerate(t["method"]) if name == method]
    ends = sorted({t["episode_start"][i] + t["episodes"][i] for i in rows})
    out: dict[str, list[tuple[int, float]]] = {}
    for end in ends:
        block = [i for i in rows if t["episode_start"][i] + t["episodes"][i] == end]
        out.setdefault("success", []).append((end, np.mean([t["success"][i] for i in block])))
        for k in KINDS:
            out.setdefault(f"messages_per_episode/{k}", []).append(
                (end, np.mean([t[k][i] / t["episodes"][i] for i in block])))
        out.setdefault("deliveries_per_episode", []).append(
            (end, np.mean([t["deliveries"][i] / t["episodes"][i] for i in block])))
    return out


def _assert_scalars(got: dict, want: dict) -> None:
    for tag, points in want.items():
        assert [s for s, _ in got[tag]] == [s for s, _ in points], tag
        assert [v for _, v in got[tag]] == pytest.approx([v for _, v in points], abs=1e-6), tag


@pytest.mark.slow
def test_a_sweep_writes_each_block_as_it_ends_one_run_per_method(tmp_path):
    out, tb = tmp_path / "sw", tmp_path / "tb"
    args = ["sweep", "--methods", "idqn,metl-es", "--seeds", "2", "--episodes", "8", "--block", "4", "--eval-every",
            "4", "--eval-episodes", "2", "--no-progress", "--workers", "1", "--out", str(out), "--tensorboard", str(tb)]
    assert kth(args + ["--until-episode", "4"]) == 0  # stops after the first block, no metrics.parquet yet
    assert not (out / "metrics.parquet").exists()
    first = _scalars(tb / "idqn")
    assert [s for s, _ in first["success"]] == [4]  # written when the block ended, not at the sweep's end
    assert kth(["sweep", "--resume", str(out), "--no-progress", "--tensorboard", str(tb)]) == 0
    assert [s for s, _ in _scalars(tb / "idqn")["success"]] == [4, 8]  # block 0 once
    assert _runs(tb) == {"idqn", "metl-es"}
    table, evals = pq.read_table(out / "metrics.parquet"), pq.read_table(out / "eval.parquet")
    for method in ("idqn", "metl-es"):
        got = _scalars(tb / method)
        _assert_scalars(got, _expected(table, method))
        e = evals.to_pydict()
        want = [(p, np.mean([v for a, v, name in zip(e["after_episodes"], e["eval_success"], e["method"])
                             if a == p and name == method])) for p in (4, 8)]
        _assert_scalars(got, {"greedy/success": want})
    assert max(v for _, v in _scalars(tb / "metl-es")["messages_per_episode/experience"]) > 0  # it shares
    assert all(v == 0 for _, v in _scalars(tb / "idqn")["messages_per_episode/experience"])


@pytest.mark.slow
def test_a_grid_writes_one_run_per_cell_and_method(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text('scenarios = ["3a5m"]\nmethods = ["idqn,metl-es"]\nseed-ranges = ["0-1"]\n'
                    '[options]\nepisodes = 4\nblock = 2\n[readings.base]\n[readings.fast]\nlr = 0.1\n')
    tb = tmp_path / "tb"
    assert kth(["grid", str(grid), "--out", str(tmp_path / "out"), "--no-progress", "--tensorboard", str(tb)]) == 0
    cells = [f"3a5m/{r}/idqn+metl-es/seeds-0-1" for r in ("base", "fast")]
    assert _runs(tb) == {f"{c}/{mth}" for c in cells for mth in ("idqn", "metl-es")}
    for c in cells:
        table = pq.read_table(tmp_path / "out" / c / "metrics.parquet")
        for method in ("idqn", "metl-es"):
            _assert_scalars(_scalars(tb / c / method), _expected(table, method))


@pytest.mark.slow
def test_a_run_writes_its_blocks_success_and_at_its_end_the_messages(tmp_path):
    out, tb = tmp_path / "run", tmp_path / "tb"
    r = subprocess.run([sys.executable, "-m", "launch", "run", "--method", "metl-es", "--episodes", "4", "--block",
                        "2", "--eval-every", "2", "--eval-episodes", "1", "--out", str(out), "--no-progress",
                        "--tensorboard", str(tb)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert _runs(tb) == {"metl-es"}
    got = _scalars(tb / "metl-es")
    outcomes = np.load(out / "episodes.npz")["outcomes"]
    assert got["success"] == [(2, pytest.approx((outcomes[:2] == Outcome.TARGET).mean())),
                              (4, pytest.approx((outcomes[2:] == Outcome.TARGET).mean()))]
    _assert_scalars(got, _expected(pq.read_table(out / "metrics.parquet"), "metl-es"))
    e = pq.read_table(out / "eval.parquet").to_pydict()
    _assert_scalars(got, {"greedy/success": list(zip(e["after_episodes"], e["eval_success"]))})


def _progress(episode: int, targets: int) -> m.Progress:
    return m.Progress(episode, 10, np.array([Outcome.TARGET] * targets + [Outcome.MINE] * (3 - targets)), 0, 1.0)


def test_a_resumed_run_writes_live_the_blocks_it_saw_whole_and_drops_what_came_after_its_checkpoint(tmp_path):
    """Blocks of 4 from episode 0. A first invocation wrote blocks 0-1 and then died; the run resumes at its
    checkpoint, episode 2: block 0 is only half seen (its success stays the first invocation's), block 1 (4-7) is
    written as episode 7 ends, the last, short block (8) at episode 8; the first invocation's block 1 is gone."""
    first = RunScalars(tmp_path / "tb", "idqn", first=0, block=4, end=9, start=0)
    for e in range(8):
        first.update(_progress(e, 3))
    first.close()
    live = RunScalars(tmp_path / "tb", "idqn", first=0, block=4, end=9, start=2)
    for e, targets in zip(range(2, 9), (3, 3, 0, 1, 2, 3, 1)):
        live.update(_progress(e, targets))
    rows = [metrics.block_table("idqn", np.array([0]), b, 4 * b, np.full((1, k, 3), Outcome.TARGET),
                                np.full((1, k, 3), 5), np.full((1, k), 10), np.full((1, k), 30))
            for b, k in ((0, 4), (1, 4), (2, 1))]
    metrics.write_parquet(rows, tmp_path / "metrics.parquet")
    live.finish(tmp_path)
    live.close()
    got = _scalars(tmp_path / "tb" / "idqn")
    assert got["success"] == [(4, 1.0), (8, pytest.approx(0.5)), (9, pytest.approx(1 / 3))]  # live, not the file's
    assert got["messages_per_episode/advice_query"] == [(4, 5.0), (8, 5.0), (9, 5.0)]
    assert got["deliveries_per_episode"] == [(4, 10.0), (8, 10.0), (9, 10.0)]
    assert "greedy/success" not in got  # no eval.parquet


BLOCK_WRITER = ("import sys\nclass NoWriter:\n    def find_spec(self, name, path=None, target=None):\n"
                "        if name.split('.')[0] == 'tensorboardX':\n            raise ModuleNotFoundError(name)\n"
                "sys.meta_path.insert(0, NoWriter())\nfrom launch.cli import main\nsys.exit(main(sys.argv[1:]))\n")


@pytest.mark.parametrize("command", [["sweep", "--episodes", "2", "--seeds", "1"], ["run", "--episodes", "2"],
                                     ["grid", "missing.toml"]])
def test_tensorboard_without_its_writer_is_a_one_line_error(command, tmp_path):
    r = subprocess.run([sys.executable, "-c", BLOCK_WRITER, *command, "--out", str(tmp_path / "out"), "--tensorboard",
                        str(tmp_path / "tb")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"kth {command[0]}: error: --tensorboard needs tensorboardX: pip install "
                                             "'kth[tensorboard]' (or -e '.[tensorboard]' in a clone)"]
    assert not (tmp_path / "out").exists() and not (tmp_path / "tb").exists()
