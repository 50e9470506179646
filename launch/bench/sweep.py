"""``kth bench sweep``: the batched engine beside a plain per-agent loop, measured in one run.

See :mod:`launch.bench.sweep_throughput` for what each side does.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench sweep``."""
    p = subparsers.add_parser("sweep", help="engine agent-steps/s vs a plain per-agent torch loop, and memory",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="3a5m")
    p.add_argument("--method", default="idqn")
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--episodes", type=int, default=20, help="engine episodes measured")
    p.add_argument("--plain-seeds", type=int, default=2, help="seeds of the plain loop (its rate is per agent)")
    p.add_argument("--plain-episodes", type=int, default=3)
    p.add_argument("--workers", type=int, default=None,
                   help="engine worker processes (default: the usable cores, at most --seeds); "
                        "one worker is measured too")
    p.add_argument("--threads", type=int, default=1, help="torch threads for both")
    p.add_argument("--no-memory", action="store_true", help="skip the 15a3m, 30-seed peak-RSS child")
    p.add_argument("--no-15a3m", action="store_true",
                   help="skip the one-worker engine rate at 15a3m (the same seeds and episodes)")
    p.add_argument("--json", type=Path, help="write the figures here")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    import torch

    from protocol.run_files import write_json
    from protocol.versions import versions
    from launch.bench.sweep_throughput import engine_rate, peak_rss, plain_loop_rate

    from launch.commands.sweep import resolve_workers
    from agent_node.kernel import PATH

    torch.set_num_threads(args.threads)
    print(f"learner step: {PATH}")
    try:
        workers = resolve_workers(args.workers, args.seeds)
    except ValueError as err:
        raise SystemExit(f"kth bench sweep: error: {err}") from None
    engines = [engine_rate(args.scenario, args.method, args.seeds, args.episodes, workers=w)
               for w in sorted({1, workers})]
    for e in engines:
        print(f"engine     {args.scenario} {args.method} x{args.seeds} seeds, {e['workers']} worker(s): "
              f"{e['agent_steps_per_s']:9.0f} agent-steps/s ({e['agent_steps'] / e['cpu_s']:.0f} per CPU-s; "
              f"host steal {100 * e['host_steal_share']:.0f} %)")
    if not args.no_15a3m and args.scenario != "15a3m":
        big = engine_rate("15a3m", args.method, args.seeds, args.episodes, workers=1)
        print(f"engine     15a3m {args.method} x{args.seeds} seeds, 1 worker(s): {big['agent_steps_per_s']:9.0f} "
              f"agent-steps/s ({big['agent_steps'] / big['cpu_s']:.0f} per CPU-s; "
              f"host steal {100 * big['host_steal_share']:.0f} %)")
    else:
        big = None
    engine = engines[-1]
    plain = plain_loop_rate(args.scenario, args.plain_seeds, args.plain_episodes)
    print(f"plain loop {args.scenario} x{args.plain_seeds} seeds, 1 process:  {plain['agent_steps_per_s']:9.0f} agent-steps/s "
          f"({plain['agent_steps'] / plain['cpu_s']:.0f} per CPU-s; host steal {100 * plain['host_steal_share']:.0f} %)")
    ratio = engine["agent_steps_per_s"] / plain["agent_steps_per_s"]
    # Per CPU-second of each side's processes: what batching alone buys, less sensitive to other load.
    cpu_ratio = (engine["agent_steps"] / engine["cpu_s"]) / (plain["agent_steps"] / plain["cpu_s"])
    print(f"ratio engine ({engine['workers']} worker(s)) / plain loop: {ratio:.1f}x wall-clock, "
          f"{cpu_ratio:.1f}x per CPU-second")
    out = {"learner_kernel": PATH, "engine": engine, "engine_by_workers": engines, "engine_15a3m": big,
           "plain_loop": plain, "ratio": ratio,
           "ratio_per_cpu_s": cpu_ratio,
           "engine_agent_steps_per_s": engine["agent_steps_per_s"],
           "plain_loop_agent_steps_per_s": plain["agent_steps_per_s"],
           "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"}, "versions": versions()}
    if not args.no_memory:
        rss = peak_rss("15a3m", 30)
        out["peak_rss_15a3m_30_seeds_bytes"] = rss
        print(f"peak RSS, 15a3m x30 seeds, full replay buffers: {rss / 2**30:.2f} GiB")
    if args.json:
        write_json(args.json, out)
    return 0
