"""``kth sweep``: many seeds of several methods in one process, batched over (seed, agent)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from agent_node.methods import METHOD_NAMES
from env_server.mnt_core import SCENARIOS


def add_learner_options(parser: argparse.ArgumentParser) -> None:
    """Options of the shared learner, transfer rules and environment; the defaults are SPEC's and the scenario's.

    Options not given are left out of the namespace (``argparse.SUPPRESS``), so that only what the
    user set becomes an override.
    """
    opt = dict(default=argparse.SUPPRESS)
    g = parser.add_argument_group("shared learner (the same for every method)")
    g.add_argument("--lr", type=float, help="SGD learning rate (default 0.5)", **opt)
    g.add_argument("--gamma", type=float, help="discount (default 0.5)", **opt)
    g.add_argument("--buffer-size", type=int, help="replay capacity per agent (default 10000)", **opt)
    g.add_argument("--batch-size", type=int, help="replay minibatch (default 32)", **opt)
    g.add_argument("--target-sync", type=int, help="learning steps between target copies (default 100)", **opt)
    g = parser.add_argument_group("transfer rules")
    g.add_argument("--scale-form", choices=("text", "printed"),
                   help="Eq. 13: 'text' Q*(1+exp(a-b*tau)) (default) or 'printed' Q/(1+exp(a-b*tau))", **opt)
    g.add_argument("--etl-mutation", type=float, help="eTL mutation probability (default 0.1)", **opt)
    g = parser.add_argument_group("environment overrides")
    g.add_argument("--size", type=int, help="field size (default 16)", **opt)
    g.add_argument("--n-mines", type=int, help="mines (default: the scenario's)", **opt)
    g.add_argument("--max-steps", type=int, help="steps per episode (default 30)", **opt)
    g.add_argument("--no-agent-sonar", action="store_const", const=False, dest="agent_sonar",
                   help="18-float observations without agent sonar", **opt)
    g.add_argument("--reward-mode", choices=("immediate", "sparse"), help="default immediate", **opt)


def collect_overrides(args: argparse.Namespace) -> tuple[dict, dict, dict]:
    """(env overrides, learner fields, transfer fields) given on the command line."""
    pick = lambda names: {k: getattr(args, k) for k in names if hasattr(args, k)}  # noqa: E731
    return (pick(("size", "n_mines", "max_steps", "agent_sonar", "reward_mode")),
            pick(("lr", "gamma", "buffer_size", "batch_size", "target_sync")),
            pick(("scale_form", "etl_mutation")))


def resolve_workers(workers: int | None, seeds: int, cpus: int | None = None) -> int:
    """``workers``, or by default one per CPU (default: usable core) and at most one per seed; ValueError outside 1 .. seeds."""
    if workers is None:
        return max(1, min(cpus or len(os.sched_getaffinity(0)), seeds))
    if not 1 <= workers <= seeds:
        raise ValueError(f"--workers must be in 1 .. {seeds} (the number of seeds), got {workers}")
    return workers


def config_from_args(args: argparse.Namespace):
    """The :class:`SweepConfig` of parsed ``kth sweep`` options (also each cell of ``kth grid``)."""
    from launch.sweep.runner import SweepConfig

    env, learner, transfer = collect_overrides(args)
    return SweepConfig(
        scenario=args.scenario, methods=[m.strip() for m in args.methods.split(",") if m.strip()],
        seeds=args.seeds, seed=args.seed, episodes=args.episodes, switch_episode=args.switch_episode,
        block=args.block, env_overrides=env, learner=learner, transfer=transfer)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth sweep``."""
    p = subparsers.add_parser(
        "sweep", help="many seeds x methods in one batched process (the research engine)",
        description="Train every (seed, agent) learner of each method in one process, batched, with the "
                    "same transfer code as the agent nodes. Writes per-block metrics, outcomes, summary.json "
                    "and plots to --out. Ctrl-C finishes the current block and checkpoints; --resume goes on.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--scenario", default="3a5m", help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--methods", default="idqn,metl-es,etl,kt-hybrid",
                   help=f"comma-separated, from {', '.join(METHOD_NAMES)}")
    p.add_argument("--seeds", type=int, default=30, help="number of independent runs")
    p.add_argument("--seed", type=int, default=0, help="first seed; runs use seeds S .. S+seeds-1")
    p.add_argument("--episodes", type=int, default=100_000, help="training episodes per run")
    p.add_argument("--switch-episode", type=int, default=None,
                   help="KT-Hybrid's E, the first Boosting episode (default: 10%% of --episodes)")
    p.add_argument("--block", type=int, default=100, help="episodes per metrics block")
    p.add_argument("--out", type=Path, help="output directory (required unless --resume)")
    p.add_argument("--force", action="store_true", help="overwrite an existing sweep in --out")
    p.add_argument("--resume", type=Path, metavar="DIR", help="continue the sweep in DIR with its own config")
    p.add_argument("--checkpoint-minutes", type=float, default=10.0, help="checkpoint at least this often")
    p.add_argument("--workers", type=int, default=None,
                   help="processes the seeds are split over (same results for any number; "
                        "default: the usable cores, at most --seeds)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads per worker")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the seed slices as Ray actors (the ray extra): alone, on a Ray started on this "
                        "machine; with HOST:PORT, on the running cluster whose head is there "
                        "(--workers then defaults to the cluster's CPUs)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_learner_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``kth sweep``."""
    import torch  # heavy imports here, so that `kth --help` and other commands start fast

    from launch.sweep.backends import BackendError, open_backend
    from launch.sweep.runner import SweepDirError, load_config, prepare_dir, run_sweep

    backend = None
    try:
        if args.resume is not None:
            out = args.resume
            cfg = load_config(out)
        else:
            if args.out is None:
                raise SweepDirError("--out DIR is required (or --resume DIR)")
            cfg, out = config_from_args(args), args.out
        cfg.validate()
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        resolve_workers(args.workers, cfg.seeds)
        backend = open_backend(args.ray)
        workers = resolve_workers(args.workers, cfg.seeds, backend.cpus)
        if workers > backend.cpus and args.ray:
            raise ValueError(f"--workers {workers} needs {workers} CPUs; the Ray cluster has {backend.cpus}")
        if args.resume is None:
            prepare_dir(out, cfg, args.force)
    except (ValueError, TypeError, SweepDirError, BackendError) as err:
        if backend is not None:
            backend.close()
        print(f"kth sweep: error: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    try:
        result = run_sweep(out, cfg, args.checkpoint_minutes, progress=not args.no_progress,
                           workers=workers, threads=args.threads, backend=backend)
    except BackendError as err:
        print(f"kth sweep: error: {err}\nevery checkpointed block is on disk; continue with: "
              f"kth sweep --resume {out}", file=sys.stderr)
        return 1
    finally:
        backend.close()
    if not result.complete:
        print(f"stopped; every finished block is on disk. Continue with: kth sweep --resume {out}", file=sys.stderr)
        return 130
    summary = json.loads((Path(out) / "summary.json").read_text())
    for name, m in summary["methods"].items():
        msgs = m["transfer_messages_per_episode"]
        print(f"{name:12s} success {100 * m['success_mean']:6.2f}% +- {100 * m['success_std']:5.2f}  "
              f"final {100 * m['final_success_mean']:6.2f}%  messages/episode "
              f"exp {msgs['experience']:.2f} query {msgs['advice_query']:.2f} reply {msgs['advice_reply']:.2f}")
    print(f"{summary['agent_steps_per_s']:.0f} agent-steps/s; results in {out}")
    return 0
