"""``kth sweep``: many seeds of several methods in one process, batched over (seed, agent)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from launch.commands.options import add_override_options, collect_overrides, say_replaced
from launch.sweep.config import SweepConfig
from protocol.constants import EXIT_CONFIG, EXIT_INTERRUPTED
from protocol.options import add_options, check, given, option


def resolve_workers(workers: int | None, seeds: int, cpus: int | None = None) -> int:
    """``workers``, or by default one per CPU (default: usable core) and at most one per seed; ValueError outside 1 .. seeds."""
    if workers is None:
        return max(1, min(cpus or len(os.sched_getaffinity(0)), seeds))
    if not 1 <= workers <= seeds:
        raise ValueError(f"--workers must be in 1 .. {seeds} (the number of seeds), got {workers}")
    return workers


@dataclass(kw_only=True)
class SweepCommand:
    """The options of one ``kth sweep`` invocation that do not change its results."""

    out: Path | None = option(None, "output directory (required unless --resume)", default_text="none")
    force: bool = option(False, "overwrite an existing sweep in --out")
    resume: Path | None = option(None, "continue the sweep in DIR with its own config", metavar="DIR",
                                 default_text="a new sweep")
    checkpoint_minutes: float = option(10.0, "checkpoint at least this often, in minutes", above=0)
    workers: int | None = option(None, "processes (or with --ray actors) the seeds are split over (same results "
                                 "for any number)", default_text="the usable cores or the Ray cluster's CPUs, "
                                 "at most --seeds")
    threads: int = option(1, "torch intra-op threads per worker", min=1)
    until_episode: int | None = option(None, "stop each method (checkpointed; --resume goes on) before the block "
                                       "that starts at or after episode E, e.g. past the last --keep-checkpoints-at",
                                       min=0, metavar="E", default_text="the end")
    progress: bool = option(True, "no progress bar")
    tensorboard: Path | None = option(None, "write each block's scalars to DIR/<method> as it ends, for tensorboard "
                                      "--logdir DIR (the tensorboard extra)", metavar="DIR", default_text="none")

    def __post_init__(self) -> None:
        check(self)


def config_from_args(args: argparse.Namespace) -> SweepConfig:
    """The :class:`SweepConfig` of parsed ``kth sweep`` options (also each cell of ``kth grid``)."""
    env, learner, transfer = collect_overrides(args)
    return replace(SweepConfig(**given(args, SweepConfig)), env_overrides=env, learner=learner, transfer=transfer)


def add_ray_option(p: argparse.ArgumentParser) -> None:
    """``--ray [ADDRESS]`` of ``kth sweep`` and ``kth grid`` (where the work runs, not what it gives)."""
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the seed slices as Ray actors (the ray extra): alone, on a Ray started on this "
                        "machine; with HOST:PORT, on the running cluster whose head is there")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth sweep``."""
    p = subparsers.add_parser(
        "sweep", help="many seeds x methods in one batched process (the research engine)",
        description="Train every (seed, agent) learner of each method in one process, batched, with the "
                    "same transfer code as the agent nodes. Writes per-block metrics, outcomes, summary.json "
                    "and plots to --out. Ctrl-C, SIGTERM or SIGHUP finishes the current block and checkpoints "
                    "(a second one stops at once); --resume goes on.",
    )
    add_options(p, SweepConfig)
    add_options(p, SweepCommand)
    add_ray_option(p)
    add_override_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``kth sweep``."""
    import torch  # heavy imports here, so that `kth --help` and other commands start fast

    from launch.sweep.backends import BackendError, open_backend
    from launch.sweep.runner import SweepDirError, load_config, prepare_dir, run_sweep
    from launch.tensorboard_scalars import check_writer

    backend = None
    try:
        cmd = SweepCommand(**given(args, SweepCommand))
        if cmd.resume is not None:
            out = cmd.resume
            cfg = load_config(out)
        else:
            if cmd.out is None:
                raise SweepDirError("--out DIR is required (or --resume DIR)")
            cfg, out = config_from_args(args), cmd.out
        cfg.validate()
        if cmd.resume is None:
            say_replaced(args, "kth sweep")
        if cmd.tensorboard is not None:
            check_writer()
        resolve_workers(cmd.workers, cfg.seeds)  # a bad --workers fails before Ray starts
        backend = open_backend(args.ray)
        workers = resolve_workers(cmd.workers, cfg.seeds, backend.cpus)
        if workers > backend.cpus and args.ray:
            raise ValueError(f"--workers {workers} needs {workers} CPUs; the Ray cluster has {backend.cpus}")
        if cmd.resume is None:
            prepare_dir(out, cfg, cmd.force)
    except (ValueError, TypeError, SweepDirError, BackendError) as err:
        if backend is not None:
            backend.close()
        print(f"kth sweep: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    torch.set_num_threads(cmd.threads)
    try:
        result = run_sweep(out, cfg, cmd.checkpoint_minutes, progress=cmd.progress, workers=workers,
                           threads=cmd.threads, backend=backend, until=cmd.until_episode,
                           tensorboard=cmd.tensorboard)
    except SweepDirError as err:
        print(f"kth sweep: error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except BackendError as err:
        print(f"kth sweep: error: {err}\nevery checkpointed block is on disk; continue with: "
              f"kth sweep --resume {out}", file=sys.stderr)
        return 1
    finally:
        backend.close()
    if not result.complete and not result.interrupted:
        print(f"stopped before episode {cmd.until_episode} as asked (--until-episode); go on with: "
              f"kth sweep --resume {out}", file=sys.stderr)
        return 0
    if not result.complete:
        print(f"stopped; every finished block is on disk. Continue with: kth sweep --resume {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    summary = json.loads((Path(out) / "summary.json").read_text())
    for name, m in summary["methods"].items():
        msgs = m["transfer_messages_per_episode"]
        print(f"{name:12s} success {100 * m['success_mean']:6.2f}% +- {100 * m['success_std']:5.2f}  "
              f"final {100 * m['final_success_mean']:6.2f}%  messages/episode "
              f"exp {msgs['experience']:.2f} query {msgs['advice_query']:.2f} reply {msgs['advice_reply']:.2f}"
              + (f"  greedy final {100 * m['eval_success_final']:6.2f}%" if "eval_success_final" in m else ""))
    print(f"{summary['agent_steps_per_s']:.0f} agent-steps/s; results in {out}")
    return 0
