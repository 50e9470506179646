"""``kth scale``: slopes and their interval, bad input, and one small study of real runs against the engine."""

from __future__ import annotations

import contextlib
import json
import math
import os

import pytest

from launch.scale.fit import slope, slope_ci


def test_slope_of_power_laws():
    ns = [2, 3, 5, 10]
    assert slope(ns, [4.0 * n for n in ns]) == pytest.approx(1.0)
    assert slope(ns, [0.5 * n * n for n in ns]) == pytest.approx(2.0)
    assert slope(ns, [0.0, 0.0, 0.0, 7.0]) is None  # zero counts have no logarithm
    assert slope([3], [1.0]) is None


def test_the_papers_forms_over_small_n():
    from launch.scale.fit import form_slope

    assert form_slope(1.0, [2, 3, 5]) == pytest.approx(1.0)
    # n (n - 1) from 2 to 5: 2, 6, 20 -> a least-squares slope above 2
    assert form_slope(2.0, [2, 5]) == pytest.approx(math.log(20 / 2) / math.log(5 / 2))
    assert form_slope(None, [2, 5]) is None


def test_slope_interval_over_seeds_by_hand():
    ns = [2, 4, 8]
    per_seed = {s: {n: 3.0 * n ** p for n in ns} for s, p in ((0, 1.0), (1, 1.2), (2, 1.4))}
    f = slope_ci(per_seed)
    assert f["mean"] == pytest.approx(1.2) and f["seeds"] == 3
    half = 4.303 * 0.2 / math.sqrt(3)  # t(0.975, 2 df) * sd / sqrt(3)
    assert f["ci95"] == pytest.approx([1.2 - half, 1.2 + half], abs=1e-3)
    assert slope_ci({0: {2: 1.0, 4: 2.0}})["ci95"] is None  # one seed: no interval


@pytest.mark.parametrize("argv,needle", [
    (["--methods", "qmix"], "unknown method"),
    (["--n", "1,3"], "every n must be >= 2"),
    (["--n", "3"], "two agent counts"),
    (["--n", "three"], "comma-separated integers"),
    (["--stages", "0,100"], "--stages"),
    (["--steps", "sweeps,plots"], "--steps"),
    (["--n", "2,300"], "do not fit"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_bad_input_fails_before_any_work(tmp_path, capsys, argv, needle):
    from launch.cli import main

    with pytest.raises(SystemExit) if needle == "comma-separated integers" else contextlib.nullcontext():
        assert main(["scale", *argv, "--out", str(tmp_path / "s")]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_another_study_in_the_same_directory_is_refused(tmp_path, capsys):
    from launch.cli import main

    out = tmp_path / "s"
    assert main(["scale", "--methods", "metl-es", "--n", "2,3", "--steps", "report", "--out", str(out)]) == 0
    assert "NOT COMPLETE" in (out / "scale.md").read_text()
    assert main(["scale", "--methods", "etl", "--n", "2,3", "--steps", "report", "--out", str(out)]) == 2
    assert "holds another study" in capsys.readouterr().err


def test_a_second_kth_scale_on_a_locked_directory_is_refused(tmp_path, capsys):
    import fcntl

    from launch.cli import main

    out = tmp_path / "s"
    out.mkdir()
    with open(out / ".lock", "w") as held:
        held.write("4242")
        held.flush()
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert main(["scale", "--methods", "metl-es", "--n", "2,3", "--steps", "report", "--out", str(out)]) == 2
        assert "another kth scale is working on" in (err := capsys.readouterr().err) and "pid 4242" in err
        assert not (out / "study.json").exists()
    assert main(["scale", "--methods", "metl-es", "--n", "2,3", "--steps", "report", "--out", str(out)]) == 0


@pytest.mark.slow
def test_a_small_study_counts_real_runs_equal_to_the_engine(tmp_path, capsys):
    from launch.cli import main

    out = tmp_path / "study"
    argv = ["scale", "--methods", "metl-es", "--n", "2,3", "--engine-n", "4", "--stages", "0", "--schedule", "20",
            "--seeds", "2", "--episodes", "2", "--block", "5", "--workers", "2", "--out", str(out)]
    assert main(argv) == 0
    res = json.loads((out / "scale.json").read_text())
    assert res["todo"] == [] and len(res["real"]) == 4
    assert {(e["n"], e["seed"]) for e in res["engine"]} == {(n, s) for n in (2, 3, 4) for s in (0, 1)}
    for r in res["real"]:
        assert r["record_equals_summary"] and r["equals_engine"]
        pe = r["per_episode"]
        assert pe["sent_advice_query"] == 0 and pe["sent_experience"] > 0
        assert pe["delivered_total"] == pytest.approx(pe["sent_experience"] * (r["n"] - 1))  # n - 1 receivers each
        assert pe["tcp_bytes"] > pe["transfer_bytes"] > 0
    fit = next(f for f in res["fits"] if f["quantity"] == "sent_experience")
    assert fit["real"]["seeds"] == 2 and fit["engine_all_n"]["seeds"] == 2 and fit["predicted"] == 1.0
    # The engine over the real runs' points counts what they counted: the same slopes, seed by seed.
    assert fit["engine"]["per_seed"] == pytest.approx(fit["real"]["per_seed"])
    assert fit["engine_all_n"]["per_seed"] != pytest.approx(fit["real"]["per_seed"])  # n = 4 is engine-only
    assert "| metl-es | 0 % | 3 | 2 |" in (out / "scale.md").read_text()
    assert (out / "scale.png").stat().st_size > 0
    capsys.readouterr()
    # the real runs do not wait for an engine-only sweep: n = 4's is set up after the last of them
    from launch.scale.study import sweep_dir
    last_run = max(p.stat().st_mtime_ns for p in out.glob("runs/*/*/summary.json"))
    assert (sweep_dir(out, 4, "metl-es") / "config.json").stat().st_mtime_ns > last_run
    points = sorted(out.glob("runs/*/*/scale_point.json"))
    assert len(points) == 4  # every run measured once, cached beside its summary
    mtimes = [p.stat().st_mtime_ns for p in points]
    assert main(argv) == 0  # every piece is done: nothing runs again, no record is read again
    assert "run n=" not in capsys.readouterr().err
    assert [p.stat().st_mtime_ns for p in points] == mtimes
    assert json.loads((out / "scale.json").read_text())["real"] == res["real"]


def _sigint_ignored() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _processes_naming(text: str) -> list[int]:
    """The pids of every process whose command line names ``text``."""
    from pathlib import Path

    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and d.name != str(os.getpid()):
            try:
                if text in (d / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


@pytest.mark.slow
@pytest.mark.parametrize("piece", ["run", "sweep"])
def test_a_stop_of_kth_scale_stops_the_piece_it_started(tmp_path, piece):
    """``kill`` of ``kth scale`` alone while a real run plays: the run's launcher and its nodes (in sessions of their
    own) stop with it. Ctrl-C at its terminal (its whole process group) while a sweep trains, ``kth scale`` started
    with SIGINT inherited ignored (``&`` in a script): the sweep gets one stop, so it finishes its block and
    checkpoints. Either way ``kth scale`` exits 130 and no process of the study is left."""
    import json
    import signal
    import subprocess
    import sys
    import time

    from launch.scale.study import root, sweep_dir

    out = tmp_path / "study"
    argv = ["scale", "--methods", "etl", "--n", "2,3", "--engine-n", "", "--seeds", "1", "--schedule", "5000",
            "--out", str(out)]
    if piece == "run":
        argv += ["--stages", "0", "--episodes", "4000", "--steps", "sweeps,runs"]
        started = lambda: any("agents ready" in p.read_text() for p in out.glob("runs/**/logs/env_server.log"))  # noqa: E731
    else:
        # a schedule long enough (1,800 blocks to its 90 % stage) that on a busy host the stop still lands while
        # the first sweep trains, not after the study's last piece
        argv[argv.index("--schedule") + 1] = "20000"
        argv += ["--stages", "0,90", "--episodes", "2", "--steps", "sweeps"]
        stream = sweep_dir(out, 2, "etl") / "metrics" / "etl.arrows"
        started = lambda: stream.is_file() and stream.stat().st_size > 3000  # noqa: E731
    log = tmp_path / "scale.err"  # a file, not a pipe: what it said is there to read if it does not stop
    with open(log, "w") as err_file:
        proc = subprocess.Popen([sys.executable, "-m", "launch", *argv], cwd=root(), stderr=err_file, text=True,
                                start_new_session=True, preexec_fn=_sigint_ignored if piece == "sweep" else None)
    try:
        deadline = time.monotonic() + 300  # a busy host: two sweeps' set-up, then a block or two
        while not started():
            assert time.monotonic() < deadline and proc.poll() is None, f"no {piece} started: {log.read_text()}"
            time.sleep(0.2)
        if piece == "run":
            assert len(_processes_naming(str(out))) >= 4  # the run's launcher, env server and two agents at least
            proc.send_signal(signal.SIGTERM)
        else:
            os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C
        try:
            proc.wait(timeout=240)  # the piece finishes its block and checkpoints: seconds, minutes on a busy host
        except subprocess.TimeoutExpired:
            pytest.fail(f"kth scale did not stop within 240 s of the {piece}'s stop; it said:\n{log.read_text()}")
        err = log.read_text()
    finally:
        for pid in _processes_naming(str(out)):
            os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "stopping the pieces running" in err
    assert _processes_naming(str(out)) == []
    if piece == "sweep":
        progress = json.loads((sweep_dir(out, 2, "etl") / "progress.json").read_text())["etl"]
        assert 0 < progress["checkpoint_block"] < 1800 and not progress["complete"]  # its block finished and kept
