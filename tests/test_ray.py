"""``kth sweep --ray`` on a real two-node Ray cluster of this machine: same episodes, a lost node, resume."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

pytest.importorskip("ray")
pytestmark = pytest.mark.xdist_group("ray")  # one cluster at a time: every test here on one worker

from launch.bench.ray_cluster import TwoNodeCluster  # noqa: E402
from protocol.session import free_port  # noqa: E402

from launch.sweep.config import SweepConfig  # noqa: E402
from launch.sweep.runner import prepare_dir, run_sweep  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _kth(*args: str, env=None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launch", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=240, **kw)


def _reference(tmp: Path, **cfg) -> Path:
    """The sweep in this process, one engine over every seed (``--workers 1``, one torch thread as kth sweep)."""
    torch.set_num_threads(1)  # two OpenMP threads on a loaded 2-core machine run 20x slower
    out = tmp / "reference"
    config = SweepConfig(**cfg)
    prepare_dir(out, config, force=False)
    assert run_sweep(out, config, progress=False).complete
    return out


def _assert_same_sweep(a: Path, b: Path, methods: list[str]) -> None:
    for m in methods:
        np.testing.assert_array_equal(np.load(a / "outcomes" / f"{m}.npy"), np.load(b / "outcomes" / f"{m}.npy"))
    for table in ("metrics.parquet", "eval.parquet"):
        if (a / table).exists() or (b / table).exists():
            assert pq.read_table(a / table).equals(pq.read_table(b / table)), table


@pytest.fixture(scope="module")
def cluster():
    # A short dir of its own: Ray's AF_UNIX sockets (at most 107 bytes) live under it, and pytest's tmp dirs
    # (with pytest-xdist's popen-gwN level) are too deep for them.
    with tempfile.TemporaryDirectory(prefix="kth-ray-") as tmp:
        c = TwoNodeCluster(Path(tmp))
        try:
            yield c.start()
        finally:
            c.stop()


def test_an_address_that_does_not_answer_is_a_one_line_error(tmp_path):
    r = _kth("sweep", "--ray", f"127.0.0.1:{free_port()}", "--seeds", "2", "--episodes", "4", "--out", str(tmp_path / "s"))
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "no Ray cluster answers at 127.0.0.1:" in r.stderr
    assert not (tmp_path / "s").exists()  # no work started


@pytest.mark.slow
def test_slices_on_both_nodes_give_the_episodes_of_one_process(cluster, tmp_path):
    """KT-Hybrid with each agent's own switch (``--switch-episode auto``, a low lambda: the agents switch within the
    run): the actors' episodes, evaluations and switch episodes are those of one process."""
    cfg = dict(scenario="3a5m", methods=["kt-hybrid"], seeds=3, seed=4, episodes=24, switch_episode="auto", block=4,
               eval_every=12, eval_episodes=2, transfer={"switch_lambda": 0.5})
    ref = _reference(tmp_path, **cfg)
    out = tmp_path / "ray"
    r = _kth("sweep", "--ray", cluster.address, "--workers", "2", "--scenario", "3a5m", "--methods", "kt-hybrid",
             "--seeds", "3", "--seed", "4", "--episodes", "24", "--switch-episode", "auto", "--switch-lambda", "0.5",
             "--block", "4", "--eval-every", "12", "--eval-episodes", "2", "--no-progress", "--out", str(out),
             env=cluster.env)
    assert r.returncode == 0, r.stderr
    _assert_same_sweep(ref, out, cfg["methods"])
    assert (out / "eval.parquet").exists()  # the greedy evaluations ran on the actors too
    switches = [json.loads((d / "summary.json").read_text())["methods"]["kt-hybrid"]["switch_episodes"]
                for d in (ref, out)]
    assert switches[0] == switches[1] and any(e is not None for row in switches[0].values() for e in row)
    placed = json.loads((out / "summary.json").read_text())["backend"]["kt-hybrid"]
    assert placed["backend"] == "ray" and placed["address"] == cluster.address
    assert [s["seeds"] for s in placed["slices"]] == [[4, 5], [6, 6]]
    assert len({s["node_id"] for s in placed["slices"]}) == 2  # one slice per node
    # ... and each actor's process belonged to one of the two nodes (its session), one each
    assert len({s["pid"] for s in placed["slices"]}) == 2


@pytest.mark.slow
def test_a_lost_node_is_named_checkpoints_survive_and_resume_ends_with_the_same_episodes(cluster, tmp_path):
    cfg = dict(scenario="3a5m", methods=["metl-es"], seeds=2, seed=0, episodes=90, block=3)
    out = tmp_path / "ray"
    node2 = set(cluster.pids("node2"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch", "sweep", "--ray", cluster.address, "--workers", "2", "--scenario", "3a5m",
         "--methods", "metl-es", "--seeds", "2", "--episodes", "90", "--block", "3", "--checkpoint-minutes", "0.0001",
         "--no-progress", "--out", str(out)],
        cwd=ROOT, env=cluster.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            progress = out / "progress.json"
            done = json.loads(progress.read_text())["metl-es"]["checkpoint_block"] if progress.exists() else 0
            if done >= 3:
                break
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1]
            time.sleep(0.2)
        slices = json.loads(progress.read_text())["metl-es"]["backend"]["slices"]
        lost = next(s for s in slices if s["pid"] in set(cluster.pids("node2")) - node2)  # the actor on node 2
        cluster.kill("node2")
        t_kill = time.monotonic()
        _, err = proc.communicate(timeout=120)
        detected_s = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    line = next(x for x in err.splitlines() if x.startswith("kth sweep: error:"))
    seeds = "{0}..{1}".format(*lost["seeds"])
    assert f"the Ray actor of metl-es seeds {seeds} on node" in line and f"pid {lost['pid']})" in line, err
    assert "kth sweep --resume" in err
    # Not asserted: the absence of Ray's "Attempting to recover N lost objects" line. Ray's owner logs it whenever the
    # only copy of a finished reply (a checkpoint's learner state) dies with its node; with the job's lineage
    # reconstruction disabled and the actor's calls never retried, the only recovery left to it is a copy that
    # survives elsewhere, and no task is resubmitted. Whether a reply had finished at the kill is a race. What the
    # user relies on, the error naming the slice and the resume to the same episodes, is asserted here and below.
    print(f"lost node detected after {detected_s:.1f} s: {line}")
    kept = json.loads((out / "progress.json").read_text())["metl-es"]["checkpoint_block"]
    assert 3 <= kept < 30
    state = torch.load(out / "checkpoints" / "metl-es.pt", weights_only=True)
    assert int(state["tau"].min()) > 0  # a real learner state, loadable without pickle
    r = _kth("sweep", "--resume", str(out), "--workers", "1", "--no-progress")  # locally, no Ray
    assert r.returncode == 0, r.stderr
    _assert_same_sweep(_reference(tmp_path, **cfg), out, cfg["methods"])
