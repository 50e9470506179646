"""``kth sweep`` / ``kth report``: outputs, bad input, interruption and resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from launch.cli import main as kth
from launch.sweep.metrics import block_table, summarize

ROOT = Path(__file__).resolve().parents[1]


def _sweep(out: Path, *extra: str) -> int:
    return kth(["sweep", "--scenario", "3a5m", "--seeds", "2", "--episodes", "12", "--block", "4",
                "--no-progress", "--workers", "1", "--out", str(out), *extra])


def test_block_table_and_summary_by_hand():
    # 2 seeds, 2 episodes, 2 agents. Seed 0: ep0 (target, mine), ep1 (target, target) -> success 3/4.
    # Seed 1: ep0 (timeout, collision), ep1 (target, timeout) -> success 1/4, timeout 2/4.
    outcomes = np.array([[[1, 2], [1, 1]], [[4, 3], [1, 4]]], dtype=np.int8)
    messages = np.array([[[3, 0, 0], [1, 0, 0]], [[0, 2, 1], [0, 0, 0]]])
    deliveries = np.array([[3, 1], [3, 0]])
    t = block_table("m", np.array([0, 1]), 0, 0, outcomes, messages, deliveries, np.array([[5, 4], [6, 2]]))
    assert t.column("success").to_pylist() == [0.75, 0.25]
    assert t.column("timeout").to_pylist() == [0.0, 0.5]
    assert t.column("experience").to_pylist() == [4, 0]
    assert t.column("advice_query").to_pylist() == [0, 2]
    s = summarize(t, n_episodes=2)["m"]
    assert s["success_mean"] == pytest.approx(0.5)
    # sample std of (0.75, 0.25): sqrt(((0.25)^2 + (0.25)^2) / 1) = 0.353553
    assert s["success_std"] == pytest.approx(0.3535534)
    # messages per episode: seed 0 sends 4 in 2 episodes (2.0), seed 1 sends 0 -> mean 1.0
    assert s["transfer_messages_per_episode"] == {"experience": 1.0, "advice_query": 0.5, "advice_reply": 0.25}
    assert s["deliveries_per_episode"] == pytest.approx((4 / 2 + 3 / 2) / 2)


@pytest.mark.slow
def test_sweep_writes_every_output(tmp_path):
    out = tmp_path / "sw"
    assert _sweep(out, "--methods", "idqn,kt-hybrid") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["methods"]) == {"idqn", "kt-hybrid"}
    kt = summary["methods"]["kt-hybrid"]
    assert set(kt["transfer_messages_per_episode"]) == {"experience", "advice_query", "advice_reply"}
    assert summary["config"]["switch_episode"] == 1  # 10 % of 12 episodes
    assert summary["agent_steps"] > 0 and summary["agent_steps_per_s"] > 0
    assert "torch" in summary["versions"]
    table = pq.read_table(out / "metrics.parquet")
    assert table.num_rows == 2 * 2 * 3  # methods x seeds x blocks
    outcomes = np.load(out / "outcomes" / "idqn.npy")
    assert outcomes.shape == (2, 12, 3) and set(np.unique(outcomes)) <= {1, 2, 3, 4}
    # The per-block success rates are the outcome file's, block by block.
    rows = table.filter(pc.equal(table["method"], "idqn")).to_pylist()
    for r in rows:
        s = r["seed"]
        block = outcomes[s, r["episode_start"]:r["episode_start"] + r["episodes"]]
        assert r["success"] == pytest.approx((block == 1).mean())
    assert (out / "success.png").stat().st_size > 0 and (out / "messages.png").stat().st_size > 0
    # kth report reads it back in Table 1 layout.
    report = tmp_path / "table.md"
    assert kth(["report", str(out), "--out", str(report)]) == 0
    text = report.read_text()
    assert "| idqn |" in text and "3a5m" in text and "57.39 %" in text
    # --partial reads the block streams of an unfinished sweep; on a finished one it agrees with the summary.
    assert kth(["report", "--partial", str(out), "--out", str(report), "--plots", str(tmp_path / "plots")]) == 0
    assert "first 12 episodes of each run (every sweep has finished)" in report.read_text()
    assert f"{100 * kt['success_mean']:.2f} %" in report.read_text()
    assert (tmp_path / "plots" / "success.png").exists()


def test_bad_input_fails_before_work(tmp_path, capsys):
    assert _sweep(tmp_path / "a", "--methods", "idqn,nope") == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert kth(["sweep", "--seeds", "0", "--out", str(tmp_path / "b")]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err
    assert kth(["sweep", "--scenario", "4a4m", "--out", str(tmp_path / "c")]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert _sweep(tmp_path / "d", "--methods", "kt-hybrid", "--switch-episode", "13") == 2
    assert "beyond the 12 episodes" in capsys.readouterr().err
    assert _sweep(tmp_path / "e", "--workers", "3") == 2  # 2 seeds
    assert "--workers must be in 1 .. 2" in capsys.readouterr().err
    assert not any((tmp_path / d).exists() for d in "abcde")


@pytest.mark.slow
def test_existing_dir_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "sw"
    assert _sweep(out, "--methods", "idqn") == 0
    before = (out / "summary.json").read_text()
    assert _sweep(out, "--methods", "idqn") == 2
    assert "--resume" in capsys.readouterr().err
    assert _sweep(out, "--methods", "etl") == 2
    assert "different sweep config" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == before
    assert _sweep(out, "--methods", "etl", "--force") == 0


def test_a_sweep_dir_in_use_is_refused_not_shared(tmp_path, capsys):
    """A second process continuing (or --force restarting) a running sweep is refused; its files stay as they were."""
    import fcntl

    out = tmp_path / "sw"
    assert _sweep(out, "--methods", "idqn", "--until-episode", "4") == 0
    progress = (out / "progress.json").read_text()
    capsys.readouterr()
    with open(out / ".lock", "w") as held:  # as a running sweep holds it
        held.write("4242")
        held.flush()
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert kth(["sweep", "--resume", str(out), "--no-progress"]) == 2
        assert "is being run by another process (pid 4242)" in capsys.readouterr().err
        assert _sweep(out, "--methods", "idqn", "--force") == 2
        assert "is being run by another process" in capsys.readouterr().err
        assert (out / "progress.json").read_text() == progress
    assert kth(["sweep", "--resume", str(out), "--no-progress"]) == 0  # released: it goes on
    assert json.loads((out / "summary.json").read_text())["methods"]["idqn"]["episodes"] == 12


@pytest.mark.slow
def test_sweep_checkpoints_stay_torch_files_both_ways(tmp_path):
    """checkpoints/<method>.pt: a torch.save of torch-allocated tensors (every sweep dir written before the learner
    held numpy arrays) resumes the engine where it was, and what state_file writes torch.load reads as tensors."""
    import torch

    from agent_node.methods import make_method
    from env_server.mnt_core import scenario_config
    from launch.sweep import state_file
    from launch.sweep.engine import SweepEngine

    cfg, method = scenario_config("3a5m"), make_method("metl-es", 8)
    whole = SweepEngine(cfg, method, 8, [0, 1])
    for e in range(4):
        whole.run_episode(e)
    old = tmp_path / "old.pt"
    torch.save({k: torch.tensor(v) for k, v in whole.state_dict().items()}, old)  # copies: torch's own tensors
    resumed = SweepEngine(cfg, method, 8, [0, 1])
    resumed.load_state_dict(state_file.load(old))
    state_file.save(tmp_path / "new.pt", resumed.state_dict())
    written = torch.load(tmp_path / "new.pt", weights_only=True)
    assert written.keys() == whole.state_dict().keys()
    assert all(isinstance(v, torch.Tensor) and np.array_equal(v.numpy(), whole.state_dict()[k]) for k, v in written.items())
    assert int(written["tau"].min()) > 0  # learned before the cut: the state is not the initial one
    for e in range(4, 8):
        a, b = whole.run_episode(e), resumed.run_episode(e)
        assert np.array_equal(a.outcomes, b.outcomes) and np.array_equal(a.messages, b.messages), e
    assert all(np.array_equal(v, resumed.state_dict()[k]) for k, v in whole.state_dict().items())


@pytest.mark.slow
@pytest.mark.parametrize("sig,to_group", [(signal.SIGINT, True), (signal.SIGTERM, False), (signal.SIGHUP, True)],
                         ids=["ctrl-c", "kill", "hang-up"])
def test_a_stop_signal_keeps_blocks_and_resume_gives_the_uninterrupted_result(tmp_path, sig, to_group):
    """Ctrl-C at a terminal (the whole group), ``kill`` of the sweep alone, or the terminal closed (the whole group):
    the sweep finishes its block, checkpoints and exits 130; the workers leave the signal to it."""
    args = ["--scenario", "3a5m", "--methods", "metl-es", "--seeds", "2", "--episodes", "40", "--block", "2",
            "--eval-every", "3", "--eval-episodes", "2", "--no-progress"]  # evaluation points inside and at block ends
    whole = tmp_path / "whole"
    assert kth(["sweep", *args, "--workers", "1", "--out", str(whole)]) == 0

    # Cut with the seeds split over two worker processes, resumed in one: the same episodes.
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "launch", "sweep", *args, "--workers", "2", "--out", str(cut)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    stream = cut / "metrics" / "metl-es.arrows"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not stream.exists() or stream.stat().st_size < 3000):
        time.sleep(0.05)
    if to_group:
        os.killpg(proc.pid, sig)  # as a terminal does: the workers get it too, and must leave it to the parent
    else:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "--resume" in err
    progress = json.loads((cut / "progress.json").read_text())["metl-es"]
    assert 0 < progress["checkpoint_block"] < 20 and not progress["complete"]
    assert not (cut / "summary.json").exists()

    assert kth(["sweep", "--resume", str(cut), "--no-progress", "--workers", "1"]) == 0
    np.testing.assert_array_equal(np.load(cut / "outcomes" / "metl-es.npy"), np.load(whole / "outcomes" / "metl-es.npy"))
    a = pq.read_table(cut / "metrics.parquet").to_pylist()
    b = pq.read_table(whole / "metrics.parquet").to_pylist()
    assert a == b
    assert pq.read_table(cut / "eval.parquet").to_pylist() == pq.read_table(whole / "eval.parquet").to_pylist()
    assert not (cut / "checkpoints" / "metl-es.pt").exists()
