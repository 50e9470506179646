"""``kth run``: the distributed runtime, one OS process per learner plus the env server, over Zenoh.

The configuration is checked first (a bind test of ``--listen``, a free loopback port by default,
so that a port in use fails before any child starts); then :class:`launch.run.launcher.Launcher`
starts and follows the processes. On success it writes ``summary.json``, ``episodes.npz``
(per-episode outcomes and transfer messages, comparable with ``SweepEngine``) and ``metrics.parquet``
(the per-block metrics of ``kth sweep``).

Run directory::

    summary.json        success rates, transfer messages by kind, deliveries, rejected messages,
                        advice timeouts, env-steps/s, wall time, peak RSS per process, config, versions
                        (with --eval-every: eval_success_final and the greedy evaluation's points, eval)
    episodes.npz        outcomes (E, n), steps, agent_steps, messages (E, 3), messages_per_agent (n, E, 3),
                        eval_after (P,) and eval_outcomes (P, M, n) of the greedy evaluations
    metrics.parquet     per-block rows (launch/sweep/metrics.py SCHEMA), as kth sweep writes
    eval.parquet        with --eval-every: one row per evaluation point (metrics.EVAL_SCHEMA), as kth sweep
    env_results.json    the env server's results, with every agent's report
    agent_<i>.json      each agent's own report
    processes.json      name, pid and command of every child
    logs/<name>.log     each child's log
    record/<name>.mcap  every message each child sent and received (protocol/recording.py; off with --no-record)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from launch.commands.options import add_override_options, collect_overrides, say_replaced
from launch.run.config import ConfigError, RunConfig
from protocol.constants import EXIT_CONFIG
from protocol.options import add_options, given


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth run``."""
    p = subparsers.add_parser(
        "run", help="one process per learner + the env server, over Zenoh (the distributed runtime)",
        description="Start the env server and one agent process per learner on this machine; the env server is the "
                    "run's Zenoh router on --listen, the agents its clients. Writes summary.json, episodes.npz, "
                    "metrics.parquet, success.png and messages.png to --out. Stops everything and exits non-zero "
                    "when any process dies, and exits 130 on Ctrl-C, SIGTERM or SIGHUP. The defaults are the main "
                    "job: 3a5m (3 agents, 5 mines, 16 x 16), metl-es, 3,000 episodes, seed 0, the reading set "
                    "'reference' (the sparse reward): the success rate rises from about 0.08 in the first block of "
                    "100 episodes to about 0.25 in the last (the README gives its time).",
    )
    add_options(p, RunConfig, suppress=True)  # only what the user set is in args (--from-sweep checks it)
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="go on with the run in DIR from its last complete checkpoint, with its own config "
                        "(the other options but --no-progress are ignored)")
    p.add_argument("--from-sweep", type=Path, default=None, metavar="DIR",
                   help="start from the state a kth sweep in DIR kept before --at-episode K (kth sweep "
                        "--keep-checkpoints-at) for --seed S and play --episodes M: episodes K .. K+M-1, equal to "
                        "the sweep's; the run takes the sweep's configuration (options that would change the "
                        "numbers must equal it)")
    p.add_argument("--at-episode", type=int, default=None, metavar="K", help="with --from-sweep: the first episode")
    add_override_options(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``kth run``."""
    try:
        if (args.from_sweep is None) != (args.at_episode is None):
            raise ConfigError("--from-sweep DIR and --at-episode K go together")
        if args.resume is not None:
            if args.from_sweep is not None:
                raise ConfigError("--resume and --from-sweep exclude each other")
            cfg = RunConfig.resume(args.resume)
            cfg.progress = getattr(args, "progress", True)
        elif args.from_sweep is not None:
            from launch.run.from_sweep import from_sweep_config

            if args.at_episode < 0:
                raise ConfigError(f"--at-episode must be >= 0, got {args.at_episode}")
            cfg = from_sweep_config(args.from_sweep, args.at_episode, given(args, RunConfig), *collect_overrides(args))
        else:
            env, learner, transfer = collect_overrides(args)
            cfg = RunConfig(**given(args, RunConfig), env_overrides=env, learner=learner, transfer=transfer)
        cfg.validate()
        if args.resume is None:
            say_replaced(args, "kth run")
        if cfg.tensorboard is not None:
            from launch.tensorboard_scalars import check_writer

            check_writer()
    except (ConfigError, ValueError, TypeError) as exc:
        print(f"kth run: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    from launch.run.launcher import Launcher

    if cfg.from_sweep is not None and args.resume is None:
        from launch.run.from_sweep import write_node_checkpoints

        write_node_checkpoints(cfg)

    return Launcher(cfg).run()


def standalone(argv: list[str] | None = None) -> int:
    """``python -m launch.run ...`` is ``kth run ...`` (without the other subcommands)."""
    parser = argparse.ArgumentParser(prog="kth")
    register(parser.add_subparsers(dest="command", required=True))
    return main(parser.parse_args(["run"] + (sys.argv[1:] if argv is None else list(argv))))
