"""Process death, checkpoints and resume of ``kth run``, with real processes and real Zenoh sessions.

``kill -9`` of an agent or of the env server: the launcher notices within 5 s, stops the others,
writes a summary saying what happened, exits non-zero, and every MCAP file stays readable. A run
with ``--checkpoint-every`` that is killed goes on with ``--resume`` and ends with the episodes of
a run never interrupted (the in-process engine, which equals an uninterrupted ``kth run``:
tests/test_runtime.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol.recording import open_record
from protocol.run_files import checkpoint_files, generation_dir, latest_complete, node_file, prune, write_atomic
from tests.test_runtime import ROOT, _alive, _wait_for, engine, kth_run

NODE_FILES = checkpoint_files(["agent_0", "agent_1", "agent_2"])


def _start(out: Path, method: str, episodes: int, seed: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "launch.run", "--scenario", "3a5m", "--method", method, "--episodes", str(episodes),
         "--seed", str(seed), "--out", str(out), "--no-progress", *extra], cwd=ROOT, stderr=subprocess.PIPE, text=True)


def _wait_checkpoint(out: Path, episodes: int, proc: subprocess.Popen, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while latest_complete(out / "checkpoints", NODE_FILES) is None or \
            latest_complete(out / "checkpoints", NODE_FILES) < episodes:
        if proc.poll() is not None:
            pytest.fail(f"the run ended before its checkpoint after {episodes} episodes: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            pytest.fail(f"no complete checkpoint after {episodes} episodes within {timeout} s")
        time.sleep(0.05)


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["agent_1", "env_server"])
def test_kill_9_fails_the_run_fast_with_a_summary_and_readable_records(tmp_path, victim):
    proc = _start(tmp_path, "metl-es", 100_000, 1, "--checkpoint-every", "2")
    try:
        _wait_checkpoint(tmp_path, 2, proc)
        procs = {p["name"]: p["pid"] for p in json.loads((tmp_path / "processes.json").read_text())}
        time.sleep(1.5)  # a few of the recorders' 0.5 s flushes, so the victim's file holds messages
        killed_at = time.time()
        os.kill(procs[victim], signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    assert victim in err and "SIGKILL" in err, err
    assert not any(_alive(pid) for pid in procs.values())
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["ok"] is False and s["failed_process"] == victim
    assert s["detected_at"] - killed_at < 5.0, s["detected_at"] - killed_at
    assert s["exit_codes"][victim] == -signal.SIGKILL
    assert all(code is not None for code in s["exit_codes"].values())  # every other child was stopped
    assert s["episodes_done"] >= 2 and s["checkpoint_episodes"] >= 2
    assert s["resume"] == f"kth run --resume {tmp_path}"
    rec = open_record(tmp_path)  # every process's file, the killed one read up to its last flush
    assert sorted(rec.nodes) == sorted(procs) and not rec.missing and not rec.problems, rec.describe()
    # the others closed their files on SIGTERM; the victim's holds what it flushed before the kill
    assert all(f.messages > 0 for f in rec.files if f.node != victim), rec.describe()


@pytest.mark.slow
def test_a_killed_run_resumes_and_ends_with_the_episodes_of_an_uninterrupted_one(tmp_path):
    method, episodes, seed, switch = "kt-hybrid", 24, 7, 8
    proc = _start(tmp_path, method, episodes, seed, "--switch-episode", str(switch), "--checkpoint-every", "3",
                  "--eval-every", "4", "--eval-episodes", "1")  # the env server's checkpoints carry the evaluations
    try:
        _wait_checkpoint(tmp_path, 3, proc)
        procs = {p["name"]: p["pid"] for p in json.loads((tmp_path / "processes.json").read_text())}
        os.kill(procs["agent_2"], signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    stopped = json.loads((tmp_path / "summary.json").read_text())
    assert stopped["ok"] is False and stopped["checkpoint_episodes"] < episodes

    r = subprocess.run([sys.executable, "-m", "launch.run", "--resume", str(tmp_path), "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["ok"] is True and s["resumed_at_episode"] == stopped["checkpoint_episodes"] >= 3
    assert s["advice_timeouts"] == 0 and s["rejected_messages"] == {}
    outcomes, messages = engine(method, episodes, seed, switch)
    ep = np.load(tmp_path / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes)
    assert np.array_equal(ep["messages"], messages)
    from test_eval import _trace

    _, evals, _ = _trace(method, episodes, {4, 8, 12, 16, 20, 24}, seeds=(seed,), switch=switch, m=1)
    assert np.array_equal(ep["eval_outcomes"], np.stack([e[0] for e in evals[::2]]))
    assert s["transfer_messages"] == dict(zip(["experience", "advice_query", "advice_reply"],
                                              map(int, messages.sum(0))))
    assert (tmp_path / "record.part1").is_dir()  # the first attempt's record is kept beside the new one
    log = (tmp_path / "logs" / "agent_2.log").read_text()
    assert "checkpoint after episode 2" in log and f"resuming at episode {s['resumed_at_episode']}" in log


def test_resume_errors_fail_before_any_child_starts(tmp_path):
    r = kth_run(tmp_path / "nothing", "idqn", 2, 0, cli=False)  # a finished run without checkpoints
    assert r.returncode == 0, r.stderr
    cases = {
        tmp_path / "missing": "no such directory",
        tmp_path / "bare": "not a kth run directory (no run_config.json",
        tmp_path / "nothing": "the run is complete",
    }
    (tmp_path / "bare").mkdir()
    done = json.loads((tmp_path / "nothing" / "summary.json").read_text())
    (tmp_path / "unchecked").mkdir()
    (tmp_path / "unchecked" / "run_config.json").write_text(json.dumps(done["config"]))
    cases[tmp_path / "unchecked"] = "started without --checkpoint-every"
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "run_config.json").write_text(json.dumps(done["config"] | {"checkpoint_every": 5}))
    cases[tmp_path / "empty"] = "no complete checkpoint"
    for path, needle in cases.items():
        r = subprocess.run([sys.executable, "-m", "launch.run", "--resume", str(path)], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and needle in r.stderr, (path, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Errno" not in r.stderr, r.stderr  # one clear line
        assert not (path / "logs").exists() or path.name == "nothing"


def test_a_checkpoint_is_never_half_written(tmp_path):
    path = node_file(tmp_path, 4, "agent_0", "npz")
    write_atomic(path, lambda tmp: tmp.write_bytes(b"the whole checkpoint"))

    def crash(tmp: Path) -> None:
        tmp.write_bytes(b"half a checkpoint")
        raise OSError("disk full")

    with pytest.raises(OSError):
        write_atomic(path, crash)
    assert path.read_bytes() == b"the whole checkpoint"  # the old one, whole


def test_the_latest_complete_generation_and_pruning(tmp_path):
    files = checkpoint_files(["agent_0"])
    for e, names in ((2, files), (4, files), (6, files[:1])):  # the agent died while writing generation 6
        for name in names:
            generation_dir(tmp_path, e).mkdir(parents=True, exist_ok=True)
            (generation_dir(tmp_path, e) / name).write_bytes(b"x")
    assert latest_complete(tmp_path, files) == 4
    prune(tmp_path, "env_server", "npz")  # keeps its last two: 4 and 6
    assert not (generation_dir(tmp_path, 2) / "env_server.npz").exists()
    assert (generation_dir(tmp_path, 2) / "agent_0.npz").exists()
    prune(tmp_path, "agent_0", "npz")  # it has 2 and 4: both kept
    assert latest_complete(tmp_path, files) == 4
    prune(tmp_path, "agent_0", "npz", keep=1)
    assert not generation_dir(tmp_path, 2).exists()  # emptied, removed
    assert latest_complete(tmp_path, files) == 4


@pytest.mark.slow
def test_a_run_with_user_password_authentication(tmp_path):
    """kth run --zenoh-config FILE: the router and every process use the file; the run equals the engine, and a
    session without the credentials cannot join the router."""
    from protocol.session import SessionError, open_session
    from tests.test_runtime import free_port

    users = tmp_path / "users.txt"
    users.write_text("kth:s3cret\n")
    conf = tmp_path / "zenoh.json5"
    conf.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "kth", "password": "s3cret", "dictionary_file": str(users)}}}}))
    port = free_port()
    episodes = 60
    proc = _start(tmp_path / "run", "metl-es", episodes, 2, "--zenoh-config", str(conf),
                  "--listen", f"tcp/127.0.0.1:{port}")
    try:
        _wait_for(tmp_path / "run" / "logs" / "env_server.log", "agents ready", 180)  # the router is up and in use
        with pytest.raises(SessionError, match="cannot open a Zenoh client session"):
            open_session("client", connect=[f"tcp/127.0.0.1:{port}"])
        assert proc.poll() is None, "the run ended before the check: it proved nothing"
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    outcomes, messages = engine("metl-es", episodes, 2)
    ep = np.load(tmp_path / "run" / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes) and np.array_equal(ep["messages"], messages)
    cmds = [p["cmd"] for p in json.loads((tmp_path / "run" / "processes.json").read_text())]
    assert len(cmds) == 4 and all(f"--zenoh-config {conf}" in c for c in cmds)
