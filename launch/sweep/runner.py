"""A sweep: methods x seeds of one scenario, in blocks, with checkpoints and resume.

Layout of a sweep directory::

    config.json           the full configuration, seeds and versions
    metrics/<m>.arrows    per-block rows of method m, appended as blocks finish
    metrics/<m>.eval.arrows  greedy evaluation rows of method m (with --eval-every), likewise
    outcomes/<m>.npy      (seeds, episodes, agents) int8 outcome of every agent-episode
    outcomes/<m>.boosting.npy  the same shape, of a switching method: 1 where the agent played after its switch
    checkpoints/<m>.pt    learner state at the last checkpointed block (tensors only)
    checkpoints/<m>.ep<K>.pt   learner state before episode K, kept (--keep-checkpoints-at; kth run --from-sweep)
    progress.json         blocks finished and checkpointed per method
    metrics.parquet, summary.json, success.png, messages.png   when the sweep is complete
    eval.parquet, eval.png                                     too, with --eval-every
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agent_node.config import LearnerConfig, TransferConfig
from agent_node.methods import switching_methods
from env_server.mnt_core import scenario_config
from launch.sweep import metrics, state_file, stats
from launch.sweep.backends import Backend, LocalBackend
from launch.sweep.config import SweepConfig
from launch.tensorboard_scalars import Scalars
from protocol import evaluation
from protocol.run_files import write_json
from protocol.stop_signals import handled
from protocol.versions import versions


class SweepDirError(RuntimeError):
    """The output directory cannot be used as asked."""


def prepare_dir(out: Path, cfg: SweepConfig, force: bool) -> None:
    """Create ``out`` for a new sweep; refuse to overwrite results unless ``force``."""
    out = Path(out)
    cfg_file = out / "config.json"
    if cfg_file.exists() and not force:
        old = json.loads(cfg_file.read_text()).get("config")
        if old == cfg.to_json():
            raise SweepDirError(f"{out} already holds this sweep; continue it with --resume {out} "
                                f"or start again with --force")
        raise SweepDirError(f"{out} holds a different sweep config; use another --out or --force to overwrite")
    if holds_files(out) and not cfg_file.exists() and not force:
        raise SweepDirError(f"{out} is not empty and holds no sweep; use another --out or --force")
    out.mkdir(parents=True, exist_ok=True)
    with dir_lock(out):
        _clear(out, cfg)


def holds_files(out: Path) -> bool:
    """``out`` exists and holds something besides a sweep's lock file."""
    return out.exists() and any(f.name != ".lock" for f in out.iterdir())


def _clear(out: Path, cfg: SweepConfig) -> None:
    """Remove a previous sweep's files from ``out`` and write ``cfg`` as its config.json."""
    for sub in ("metrics", "outcomes", "checkpoints"):
        d = out / sub
        if d.exists():
            for f in d.iterdir():
                f.unlink()
        d.mkdir(parents=True, exist_ok=True)
    for f in ("progress.json", "summary.json", "metrics.parquet", "success.png", "messages.png", "eval.parquet",
              "eval.png"):
        (out / f).unlink(missing_ok=True)
    write_json(out / "config.json", {"config": cfg.to_json(), "readings": cfg.readings(), "versions": versions()})


def load_config(out: Path) -> SweepConfig:
    """The config of an existing sweep dir, for --resume."""
    cfg_file = Path(out) / "config.json"
    if not cfg_file.exists():
        raise SweepDirError(f"{out} holds no sweep (no config.json) to resume")
    return SweepConfig.from_json(json.loads(cfg_file.read_text())["config"])


@contextlib.contextmanager
def dir_lock(out: Path):
    """Hold ``out/.lock`` (an exclusive ``flock``) while a sweep runs in ``out``.

    Two processes continuing one sweep would interleave its metrics and checkpoints; the second is
    refused with :class:`SweepDirError`. The lock goes with the process (a killed sweep leaves none).
    """
    path = Path(out) / ".lock"
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "?"
            raise SweepDirError(f"{out} is being run by another process (pid {holder}); "
                                f"wait for it or stop it first") from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


class Interrupt:
    """First Ctrl-C (or SIGTERM, SIGHUP): finish the current block, checkpoint, stop. Second: stop at once."""

    def __init__(self) -> None:
        self.requested = False
        self._handling = None

    def __enter__(self) -> "Interrupt":
        self._handling = handled(self._handle)
        self._handling.__enter__()
        return self

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        tqdm.write(f"{name}: finishing the current block and saving a checkpoint (again to stop now)")

    def __exit__(self, *exc) -> None:
        self._handling.__exit__(*exc)


@dataclass
class SweepResult:
    """What :func:`run_sweep` did."""

    complete: bool
    agent_steps: int
    wall_s: float
    interrupted: bool = False  # stopped by Ctrl-C (else, when not complete, by ``until``)


def run_sweep(out: Path, cfg: SweepConfig, checkpoint_minutes: float = 10.0, progress: bool = True,
              workers: int = 1, threads: int = 1, backend: Backend | None = None,
              interrupt: "Interrupt | None" = None, bar_options: dict | None = None,
              until: int | None = None, tensorboard: Path | None = None) -> SweepResult:
    """Run (or continue) the sweep in ``out``; returns whether every method finished.

    ``workers`` > 1 splits the seeds over that many slices, run by ``backend`` (default: local
    processes; the same results on any, see :mod:`launch.sweep.backends`). ``interrupt`` and
    ``bar_options`` (extra tqdm arguments) are for sweeps run side by side (``kth grid``).
    ``until``: stop each method, checkpointed and resumable, before the block that starts at or after this episode.
    ``tensorboard``: write each block's scalars to ``tensorboard/<method>`` as it ends
    (:mod:`launch.tensorboard_scalars`).
    Raises :class:`SweepDirError` when another process is running the sweep in ``out``.
    """
    with dir_lock(out):
        return _run_locked(Path(out), cfg, checkpoint_minutes, progress, workers, threads, backend, interrupt,
                           bar_options, until, tensorboard)


def _run_locked(out: Path, cfg: SweepConfig, checkpoint_minutes: float, progress: bool, workers: int, threads: int,
                backend: Backend | None, interrupt: "Interrupt | None", bar_options: dict | None,
                until: int | None, tensorboard: Path | None) -> SweepResult:
    backend = backend or LocalBackend()
    progress_file = out / "progress.json"
    state = json.loads(progress_file.read_text()) if progress_file.exists() else {}
    n_blocks = -(-cfg.episodes // cfg.block)
    env_cfg = scenario_config(cfg.scenario, **cfg.env_overrides)
    total = len(cfg.methods) * cfg.episodes
    done_eps = sum(min(state.get(m, {}).get("checkpoint_block", 0) * cfg.block, cfg.episodes) for m in cfg.methods)
    bar = tqdm(total=total, initial=done_eps, unit="ep", disable=not progress, dynamic_ncols=True,
               **{"desc": f"{cfg.scenario} x{cfg.seeds} seeds", **(bar_options or {})})
    agent_steps, t0 = 0, time.perf_counter()
    with contextlib.nullcontext(interrupt) if interrupt else Interrupt() as interrupt:
        for name in cfg.methods:
            entry = state.setdefault(name, {"checkpoint_block": 0, "complete": False})
            if entry["complete"]:
                continue
            engine = backend.open(env_cfg, cfg.method(name), cfg.episodes, cfg.seed_list,
                                  LearnerConfig(**cfg.learner), TransferConfig(**cfg.transfer), workers, threads)
            entry["backend"] = backend.describe(engine)
            start_block = entry["checkpoint_block"]
            ckpt = out / "checkpoints" / f"{name}.pt"
            if start_block:
                engine.load_state_dict(state_file.load(ckpt))
            outcomes = _outcomes_file(out / "outcomes" / f"{name}.npy", (cfg.seeds, cfg.episodes, env_cfg.n_agents))
            phases = _outcomes_file(boosting_file(out, name), outcomes.shape) if switching_methods([name]) else None
            stream = metrics.BlockStream(out / "metrics" / f"{name}.arrows", keep_blocks=start_block)
            eval_stream = metrics.BlockStream(out / "metrics" / f"{name}.eval.arrows", keep_blocks=start_block,
                                              schema=metrics.EVAL_SCHEMA)
            board = Scalars(Path(tensorboard) / name, start_block * cfg.block) if tensorboard is not None else None
            last_ckpt = time.monotonic()
            try:
                for block in range(start_block, n_blocks):
                    e0, e1 = block * cfg.block, min((block + 1) * cfg.block, cfg.episodes)
                    if e0 in cfg.keep_checkpoints_at and not kept_checkpoint(out, name, e0).exists():
                        _save_checkpoint(kept_checkpoint(out, name, e0), engine)
                    if until is not None and e0 >= until:
                        if block > entry["checkpoint_block"]:
                            outcomes.flush()
                            if phases is not None:
                                phases.flush()
                            _save_checkpoint(ckpt, engine)
                            entry.update(checkpoint_block=block)
                            write_json(progress_file, state)
                        break
                    results = []
                    for a, b in _segments(e0, e1, cfg.eval_every):
                        results += engine.run_block(a, b, lambda: bar.update(1))
                        if evaluation.follows(b, cfg.eval_every):
                            m = evaluation.size(b, cfg.episodes, cfg.eval_episodes, cfg.eval_final)
                            rows = metrics.eval_table(name, cfg.seed_list, block, b, engine.evaluate(m))
                            eval_stream.write(rows)
                            if board is not None:
                                board.evals(rows)
                    outcomes[:, e0:e1] = np.stack([r.outcomes for r in results], axis=1)
                    if phases is not None:
                        phases[:, e0:e1] = np.stack([r.boosting for r in results], axis=1)
                    rows = metrics.block_table(
                        name, cfg.seed_list, block, e0, outcomes[:, e0:e1],
                        np.stack([r.messages for r in results], axis=1),
                        np.stack([r.deliveries for r in results], axis=1),
                        np.stack([r.agent_steps for r in results], axis=1))
                    stream.write(rows)
                    if board is not None:
                        board.blocks(rows)
                    agent_steps += int(sum(r.agent_steps.sum() for r in results))
                    bar.set_postfix(method=name, success=f"{np.mean([(r.outcomes == 1).mean() for r in results]):.3f}")
                    finished = block + 1 == n_blocks
                    due = time.monotonic() - last_ckpt > 60 * checkpoint_minutes
                    if finished or due or interrupt.requested:
                        outcomes.flush()
                        if phases is not None:
                            phases.flush()
                        if not finished:
                            _save_checkpoint(ckpt, engine)
                        entry.update(checkpoint_block=block + 1, complete=finished)
                        write_json(progress_file, state)
                        last_ckpt = time.monotonic()
                    if interrupt.requested:
                        break
            finally:
                engine.close()
                stream.close()
                eval_stream.close()
                if board is not None:
                    board.close()
                del outcomes, phases
            if interrupt.requested:
                break
            if entry["complete"]:
                ckpt.unlink(missing_ok=True)
        interrupted = interrupt.requested
    bar.close()
    complete = all(state.get(m, {}).get("complete") for m in cfg.methods)
    wall = time.perf_counter() - t0
    if complete:
        finish(out, cfg, agent_steps, wall, {m: state[m].get("backend") for m in cfg.methods})
    return SweepResult(complete, agent_steps, wall, interrupted)


def _segments(first: int, stop: int, every: int | None) -> list[tuple[int, int]]:
    """Episodes ``first .. stop - 1`` cut after every evaluation point, as (start, stop) pairs."""
    cuts = [p for p in evaluation.points(stop, every) if first < p < stop]
    bounds = [first, *cuts, stop]
    return list(zip(bounds[:-1], bounds[1:]))


def kept_checkpoint(out: Path, method: str, episode: int) -> Path:
    """The learners' state of ``method`` before ``episode``, kept by ``--keep-checkpoints-at``."""
    return Path(out) / "checkpoints" / f"{method}.ep{episode}.pt"


def boosting_file(out: Path, method: str) -> Path:
    """(seeds, episodes, agents) int8 of a switching method: 1 where the agent played the episode in the phase after
    its switch."""
    return Path(out) / "outcomes" / f"{method}.boosting.npy"


def switch_episodes(out: Path, cfg: SweepConfig) -> dict[str, dict[str, list[int | None]]]:
    """Per switching method of a complete sweep: seed -> each agent's first episode after its switch (None: it never
    switched), from :func:`boosting_file`."""
    found = {}
    for name in switching_methods(cfg.methods):
        phases = np.load(boosting_file(out, name), mmap_mode="r").astype(bool)
        first = np.where(phases.any(1), phases.argmax(1), -1)
        found[name] = {str(seed): [int(e) if e >= 0 else None for e in row] for seed, row in zip(cfg.seed_list, first)}
    return found


def _outcomes_file(path: Path, shape: tuple[int, int, int]) -> np.memmap:
    if path.exists():
        return np.load(path, mmap_mode="r+")
    return np.lib.format.open_memmap(path, mode="w+", dtype=np.int8, shape=shape)


def _save_checkpoint(path: Path, engine) -> None:
    state_file.save(path, engine.state_dict())


def finish(out: Path, cfg: SweepConfig, agent_steps: int, wall_s: float, backends: dict | None = None) -> dict:
    """Write metrics.parquet, summary.json and the plots of a complete sweep.

    ``backends``: per method, where its slices ran last (:meth:`Backend.describe`).
    """
    from launch.sweep import plots

    tables = [metrics.read_stream(out / "metrics" / f"{m}.arrows") for m in cfg.methods]
    table = metrics.write_parquet(tables, out / "metrics.parquet")
    evals = None
    if cfg.eval_every is not None:
        evals = metrics.write_parquet(
            [metrics.read_stream(out / "metrics" / f"{m}.eval.arrows", metrics.EVAL_SCHEMA) for m in cfg.methods],
            out / "eval.parquet", metrics.EVAL_SCHEMA)
    methods = metrics.summarize(table, cfg.episodes, evals=evals)
    for name, episodes in switch_episodes(out, cfg).items():
        methods[name]["switch_episodes"] = episodes
    summary = {
        "scenario": cfg.scenario,
        "methods": methods,
        "agent_steps": int(np.asarray(table["agent_steps"]).sum()),
        "wall_s": wall_s,
        "agent_steps_per_s": agent_steps / wall_s if wall_s > 0 else None,
        "agent_steps_this_session": agent_steps,
        "backend": backends or {},
        "statistics": stats.DESCRIPTION,
        "config": cfg.to_json(),
        "readings": cfg.readings(),
        "versions": versions(),
    }
    write_json(out / "summary.json", summary)
    plots.plot_sweep(table, out, title=f"{cfg.scenario}, {cfg.seeds} seeds",
                     switch_episode=cfg.to_json().get("switch_episode"), evals=evals)
    return summary
