"""``kth scale``: transfer messages, deliveries and bytes against the number of agents, at stages of training.

One field and mine count for every n (``--scenario`` with its agent count overridden). Per (n, method) a
sweep of ``--seeds`` seeds batched over a ``--schedule``-episode schedule keeps the learners' state at
each ``--stages`` percent; from each state and seed a real ``kth run --from-sweep`` plays ``--episodes``
episodes (one process per learner, Zenoh, recorded), counted from its MCAP record and the kernel's TCP
counters; the engine counts the same windows (and, for ``--engine-n``, more agents than real runs reach).
It writes ``scale.json``, ``scale.md`` and ``scale.png`` with log-log slopes per kind, a 95 % interval
over the seeds, beside the paper's Eq. 16-19.

Every piece (a sweep, a run, an engine window) is kept in ``--out`` and skipped once complete, in this
order: the sweeps of the real runs' n, the real runs, the sweeps of ``--engine-n``, the engine windows (so
the real runs do not wait for the engine-only sweeps, the longest). The study goes on where it stopped,
``--steps`` picks which pieces to work on now and ``--max-minutes`` stops starting new ones after that long.
``--workers W`` runs W sweeps, or W real runs, at a time (each is a process of its own, or a group of them).
One ``kth scale`` works on a directory at a time (a lock file). Ctrl-C or SIGTERM stops the pieces running (a
sweep checkpoints, a run starts again next time) and exits 130. The tables say what is complete and what is not.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

from agent_node.methods import parse_switch_episode
from launch import reading_sets
from protocol.constants import EXIT_INTERRUPTED
from protocol.stop_signals import handled

STEPS = ("sweeps", "runs", "engine", "report")


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _study(args: argparse.Namespace):
    """The study of the command line; ValueError naming the first bad option."""
    from agent_node.methods import METHOD_NAMES, REGISTRY, switching_methods
    from env_server.mnt_core import scenario_config
    from launch.scale.study import Study

    text = args.methods if args.methods is not None else ",".join(s.name for s in REGISTRY.values() if s.sends())
    methods = tuple(m for m in text.split(",") if m)
    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown or not methods:
        raise ValueError(f"unknown method(s) {', '.join(unknown) or '(none)'}; known: {', '.join(METHOD_NAMES)}")

    for name, values in (("--n", args.n), ("--engine-n", args.engine_n)):
        if any(n < 2 for n in values):
            raise ValueError(f"{name}: every n must be >= 2 (transfer needs a peer), got {list(values)}")
    if len(args.n) < 2:
        raise ValueError(f"--n needs two agent counts or more to fit a slope, got {list(args.n)}")
    for n in (*args.n, *args.engine_n):
        scenario_config(args.scenario, n_agents=n)
    if not args.stages or any(not 0 <= p < 100 for p in args.stages):
        raise ValueError(f"--stages: percents of the schedule in 0 .. 99, got {list(args.stages)}")
    for name in ("schedule", "seeds", "episodes", "block", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    reading_sets.get(args.reading_set)
    study = Study(args.scenario, tuple(sorted(set(args.n))), tuple(sorted(set(args.engine_n) - set(args.n))), methods,
                  tuple(sorted(set(args.stages))), args.schedule, args.seeds, args.seed, args.episodes, args.block,
                  args.reading_set, args.switch_episode)
    if args.switch_episode is not None and not switching_methods(methods):
        raise ValueError(f"--switch-episode applies to a method with a phase switch "
                         f"({', '.join(switching_methods(METHOD_NAMES))}), and none is among the methods")
    if max(study.starts.values()) + study.episodes > study.schedule:
        raise ValueError(f"the last stage's window ends beyond the schedule's {study.schedule} episodes")
    steps = [s for s in args.steps.split(",") if s]
    if not steps or any(s not in STEPS for s in steps):
        raise ValueError(f"--steps: among {', '.join(STEPS)}, got {args.steps!r}")
    return study


def _log(text: str) -> None:
    print(f"kth scale: {text}", file=sys.stderr, flush=True)


class _Pieces:
    """The study's child processes (a sweep, a real run): started while there is time, stopped together.

    Each runs in a session of its own, so that a stop (a terminal's Ctrl-C, or a SIGTERM to ``kth scale``) reaches
    it once, from :meth:`stop`: a sweep then finishes its block and checkpoints (a second signal would cut that
    short), a run's launcher stops its nodes. A stopped sweep goes on from there next time, a stopped run starts
    again.
    """

    def __init__(self, minutes: float | None) -> None:
        self.deadline = None if minutes is None else time.monotonic() + 60 * minutes
        self._running: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self._stopped = False

    def up(self) -> bool:
        """No new piece starts: the time is up, or the study was stopped."""
        return self._stopped or (self.deadline is not None and time.monotonic() > self.deadline)

    def run(self, cmd: list[str]) -> subprocess.CompletedProcess:
        """``cmd`` to its end (its output captured), or at once with exit 130 once stopped."""
        from launch.scale.study import root

        with self._lock:
            if self._stopped:
                return subprocess.CompletedProcess(cmd, EXIT_INTERRUPTED, "", "stopped")
            proc = subprocess.Popen(cmd, cwd=root(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    start_new_session=True)
            self._running.add(proc)
        try:
            out, err = proc.communicate()
        except KeyboardInterrupt:  # here in the main thread: the piece ends with the study
            with handled(signal.SIG_IGN):
                self.stop()
                proc.wait()
            raise
        finally:
            with self._lock:
                self._running.discard(proc)
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)

    def stop(self) -> None:
        """Start nothing more; SIGTERM every piece running (a run's launcher then stops its nodes)."""
        with self._lock:
            self._stopped = True
            for proc in self._running:
                proc.terminate()  # nothing if it has ended


def _each(pieces: Iterable, workers: int, work_on: _Pieces, work: Callable) -> None:
    """``work(piece)`` for every piece in order, ``workers`` at a time; none starts once ``work_on`` is up. On
    Ctrl-C or SIGTERM the pieces running are stopped and waited for."""
    def start(piece) -> None:
        if not work_on.up():
            work(piece)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(start, p) for p in pieces]
        try:
            for f in futures:
                f.result()  # re-raise a worker's exception here
        except KeyboardInterrupt:
            _log("interrupted: stopping the pieces running (done pieces are kept; run the same command to go on)")
            work_on.stop()
            with handled(signal.SIG_IGN):
                pool.shutdown(wait=True, cancel_futures=True)
            raise


def do_sweeps(study, out: Path, work_on: _Pieces, workers: int = 1, ns: tuple[int, ...] | None = None) -> None:
    """The sweeps of the agent counts ``ns`` (default: every n of the study): first every sweep's directory and
    initial state (seconds each: stage-0 runs can start at once), then the sweeps, smallest n first, ``workers``
    at a time."""
    from launch.scale.study import sweep_command, sweep_dir, sweep_done

    ns = (*study.ns, *study.engine_ns) if ns is None else ns
    for n in ns:
        for method in study.methods:
            if not (sweep_dir(out, n, method) / "config.json").is_file():
                cmd = sweep_command(study, out, n, method)
                cmd[cmd.index("--until-episode") + 1] = "0"
                work_on.run(cmd)

    def sweep(piece: tuple[int, str]) -> None:
        n, method = piece
        _log(f"sweep n={n} {method} ...")
        t0 = time.perf_counter()
        proc = work_on.run(sweep_command(study, out, n, method))
        tail = proc.stderr.strip().splitlines()[-1:] if proc.returncode else []
        _log(f"  sweep n={n} {method} exit {proc.returncode} in {time.perf_counter() - t0:.0f} s"
             + (f": {tail[0][:300]}" if tail else ""))

    _each([(n, m) for n in ns for m in study.methods if not sweep_done(study, out, n, m)], workers, work_on, sweep)


def do_runs(study, out: Path, work_on: _Pieces, workers: int = 1) -> None:
    """Every real run whose sweep has kept its stage's state, stage by stage, ``workers`` at a time."""
    from launch.scale.study import run_command, run_done, stage_ready

    def run(piece: tuple[int, int, int, str, int]) -> None:
        stage, k, n, method, seed = piece
        _log(f"run n={n} {method} stage {stage} % (episodes {k}..{k + study.episodes - 1}) seed {seed} ...")
        t0 = time.perf_counter()
        proc = work_on.run(run_command(study, out, n, method, k, seed))
        tail = proc.stderr.strip().splitlines()[-1:] or [""]
        _log(f"  exit {proc.returncode} in {time.perf_counter() - t0:.0f} s: {tail[0][:300]}")

    _each([(stage, k, n, method, seed) for stage, k in study.starts.items() for n in study.ns for method in study.methods
           for seed in study.seed_list
           if stage_ready(out, n, method, k) and not run_done(out, n, method, k, seed, study.episodes)],
          workers, work_on, run)


def do_engine(study, out: Path, work_on: _Pieces) -> None:
    from launch.scale.measure import engine_window
    from launch.scale.study import engine_file, stage_ready
    from protocol.run_files import write_json

    for n in (*study.ns, *study.engine_ns):
        for method in study.methods:
            for stage, k in study.starts.items():
                f = engine_file(out, n, method, k)
                if f.is_file() or work_on.up() or not (k == 0 or stage_ready(out, n, method, k)):
                    continue
                _log(f"engine n={n} {method} stage {stage} % ...")
                f.parent.mkdir(parents=True, exist_ok=True)
                write_json(f, {"n": n, "method": method, "k": k, "rows": engine_window(study, out, n, method, k)})


def collect(study, out: Path) -> tuple[list[dict], list[dict], list[str]]:
    """Every measured point (real, engine) and what the study still lacks."""
    from launch.scale.measure import measure_run
    from launch.scale.study import engine_file, run_dir, run_done, sweep_done

    stage_of = {k: p for p, k in study.starts.items()}
    real, engine, todo = [], [], []
    for n in (*study.ns, *study.engine_ns):
        for method in study.methods:
            if not sweep_done(study, out, n, method) and (n in study.ns or len(study.stages) > 1):
                todo.append(f"sweep n={n} {method}")
            for k in study.starts.values():
                f = engine_file(out, n, method, k)
                if f.is_file():
                    for r in json.loads(f.read_text())["rows"]:
                        engine.append({"n": n, "method": method, "k": k, "stage": stage_of[k], **r})
                elif k == 0 or n in study.ns:
                    todo.append(f"engine n={n} {method} ep{k}")
                if n not in study.ns:
                    continue
                for seed in study.seed_list:
                    if run_done(out, n, method, k, seed, study.episodes):
                        m = measure_run(run_dir(out, n, method, k, seed))
                        real.append({"n": n, "method": method, "k": k, "stage": stage_of[k], "seed": seed, **m})
                    else:
                        todo.append(f"run n={n} {method} ep{k} s{seed}")
    return real, engine, todo


def report(study, out: Path, command: str) -> dict:
    from agent_node.methods import make_method
    from launch.scale import report as rep
    from protocol.run_files import write_json

    real, engine, todo = collect(study, out)
    rep.engine_equals_real(real, engine)

    def phase_at(method: str, k: int):  # None with auto: each agent's own phase, no one slope to predict
        switch = study.switch_episode_of(method)
        return None if switch == "auto" else make_method(method, study.schedule, switch).phase(k)

    n_runs = len(study.ns) * len(study.methods) * len(study.starts) * study.seeds
    status = [f"real runs: {len(real)} of {n_runs} complete ({study.episodes} episodes each)",
              f"engine windows: {len({(e['n'], e['method'], e['k']) for e in engine})} counted",
              ("complete" if not todo else f"NOT COMPLETE: {len(todo)} pieces missing, e.g. " + ", ".join(todo[:8])
               + (" ..." if len(todo) > 8 else "") + f"; go on with: {command}")]
    res = {"command": command, "study": asdict(study) | {"starts": {str(p): k for p, k in study.starts.items()}},
           "status": status, "todo": todo, "real": real, "engine": engine,
           "fits": rep.fits(real, engine, study, phase_at)}
    write_json(out / "scale.json", res)
    (out / "scale.md").write_text(rep.markdown(res))
    if real or engine:
        rep.plot(res, out / "scale.png")
    return res


def main(args: argparse.Namespace) -> int:
    try:
        study = _study(args)
    except ValueError as exc:
        print(f"kth scale: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"kth scale: error: --out {out} is not a directory", file=sys.stderr)
        return 2
    saved = out / "study.json"
    if saved.is_file() and json.loads(saved.read_text()) != json.loads(json.dumps(study.to_json())):
        print(f"kth scale: error: {out} holds another study ({saved}); use another --out", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".lock", "a+") as lock:  # the lock goes with the file's closing, or the process's end
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            print(f"kth scale: error: another kth scale is working on {out} (pid {lock.read().strip() or '?'}); "
                  "wait for it to end or stop it", file=sys.stderr)
            return 2
        lock.truncate(0)
        lock.write(str(os.getpid()))
        lock.flush()
        return _work(study, out, args)


def _work(study, out: Path, args: argparse.Namespace) -> int:
    """:func:`main` with the study checked and its directory locked."""
    from protocol.run_files import write_json

    saved = out / "study.json"
    write_json(saved, study.to_json())
    command = ("kth scale --scenario {scenario} --methods {m} --n {ns} --engine-n {ens} --stages {st} --schedule "
               "{schedule} --seeds {seeds} --seed {seed} --episodes {episodes} --block {block} "
               "--reading-set {reading_set}{switch} --out {out}").format(
        switch="" if study.switch_episode is None else f" --switch-episode {study.switch_episode}",
        m=",".join(study.methods), ns=",".join(map(str, study.ns)), ens=",".join(map(str, study.engine_ns)),
        st=",".join(map(str, study.stages)), out=out, **{k: v for k, v in study.to_json().items()
                                                          if k in ("scenario", "schedule", "seeds", "seed",
                                                                   "episodes", "block", "reading_set")})
    work_on = _Pieces(args.max_minutes)
    steps = args.steps.split(",")
    if "sweeps" in steps:  # the real runs' sweeps first: their runs do not wait for the engine-only ones
        do_sweeps(study, out, work_on, args.workers, study.ns)
    if "runs" in steps:
        do_runs(study, out, work_on, args.workers)
    if "sweeps" in steps:
        do_sweeps(study, out, work_on, args.workers, study.engine_ns)
    if "engine" in steps:
        do_engine(study, out, work_on)
    if "report" in steps:
        res = report(study, out, command)
        for line in res["status"]:
            _log(line)
        _log(f"written {out / 'scale.md'}, {out / 'scale.json'}" + (f", {out / 'scale.png'}" if res["real"] or
                                                                     res["engine"] else ""))
        bad = [(r["method"], r["n"], r["k"], r["seed"]) for r in res["real"]
               if not r["record_equals_summary"] or r.get("equals_engine") is False]
        if bad:
            _log(f"the record, summary.json and the engine disagree for {bad}")
            return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth scale``."""
    p = subparsers.add_parser(
        "scale", help="messages, deliveries and bytes vs the number of agents, at stages of training (real runs)",
        description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", default=None,
                   help="comma-separated (default: every registered method that sends transfer messages)")
    p.add_argument("--scenario", default="3a5m", help="the field and mine count of every n (its n_agents overridden)")
    p.add_argument("--n", type=_ints, default=(2, 3, 5, 8, 10, 15, 20), help="agent counts of the real runs")
    p.add_argument("--engine-n", type=_ints, default=(30, 40, 50),
                   help="more agent counts, counted by the engine only")
    p.add_argument("--stages", type=_ints, default=(0, 25, 90), help="percents of the schedule where windows start")
    p.add_argument("--schedule", type=int, default=5000, help="the sweeps' episodes (the exploration schedule)")
    p.add_argument("--seeds", type=int, default=3, help="seeds, batched in one sweep per n and method")
    p.add_argument("--seed", type=int, default=0, help="the first seed")
    p.add_argument("--episodes", type=int, default=20, help="episodes per real run and engine window")
    p.add_argument("--block", type=int, default=10, help="the sweeps' metrics block (stage starts are rounded to it)")
    p.add_argument("--reading-set", default=reading_sets.DEFAULT, metavar="{" + ",".join(reading_sets.NAMES) + "}",
                   help="the named set of readings of every sweep and run (see kth sweep --help)")
    p.add_argument("--switch-episode", type=parse_switch_episode, default=None, metavar="{E,auto}",
                   help="KT-Hybrid's switch episode in every sweep (and so every run), or 'auto' (see kth sweep "
                        "--help) (default: 10%% of --schedule)")
    p.add_argument("--steps", default=",".join(STEPS), help=f"pieces to work on now, among {','.join(STEPS)}")
    p.add_argument("--max-minutes", type=float, default=None, help="start no new piece after this many minutes")
    p.add_argument("--workers", type=int, default=1,
                   help="sweeps, or real runs, at a time (a real run of n agents is n + 1 processes)")
    p.add_argument("--out", type=Path, required=True, help="the study's directory (sweeps/, runs/, engine/, results)")
    p.set_defaults(func=main)
