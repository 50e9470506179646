"""``kth run``: the distributed runtime, one OS process per learner plus the env server, over Zenoh.

The configuration is checked first (a bind test of ``--listen``, a free loopback port by default,
so that a port in use fails before any child starts); then :class:`launch.run.launcher.Launcher`
starts and follows the processes. On success it writes ``summary.json``, ``episodes.npz``
(per-episode outcomes and transfer messages, comparable with ``SweepEngine``) and ``metrics.parquet``
(the per-block metrics of ``kth sweep``).

Run directory::

    summary.json        success rates, transfer messages by kind, deliveries, rejected messages,
                        advice timeouts, env-steps/s, wall time, peak RSS per process, config, versions
    episodes.npz        outcomes (E, n), steps, agent_steps, messages (E, 3), messages_per_agent (n, E, 3)
    metrics.parquet     per-block rows (launch/sweep/metrics.py SCHEMA), as kth sweep writes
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

from agent_node.methods import METHOD_NAMES
from env_server.mnt_core import SCENARIOS
from launch.run.config import EXIT_CONFIG, ConfigError, RunConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth run``."""
    from launch.commands.sweep import add_learner_options

    p = subparsers.add_parser(
        "run", help="one process per learner + the env server, over Zenoh (the distributed runtime)",
        description="Start the env server and one agent process per learner on this machine; the env server is the "
                    "run's Zenoh router on --listen, the agents its clients. Writes summary.json, episodes.npz, "
                    "metrics.parquet, success.png and messages.png to --out. Stops everything and exits non-zero "
                    "when any process dies. The defaults are the main job: 3a5m (3 agents, 5 mines, 16 x 16), "
                    "metl-es, 1,200 episodes, seed 0: 2-3 minutes on 2 cores, the success rate rising from 0.13 in "
                    "the first block of 100 episodes to 0.33 in the last (KT-Hybrid does not learn visibly in that "
                    "time: see the README).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--scenario", default="3a5m", help=f"one of {', '.join(SCENARIOS)}")
    p.add_argument("--method", default="metl-es", help=f"one of {', '.join(METHOD_NAMES)}")
    p.add_argument("--episodes", type=int, default=1200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--switch-episode", type=int, default=None,
                   help="KT-Hybrid's E, the first Boosting episode (default: 10%% of --episodes)")
    p.add_argument("--run-id", default=None, help="key namespace kth/<run-id>/ (default: from the config and time)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="the env server's (the router's) endpoint (default: tcp/127.0.0.1:<a free port>)")
    p.add_argument("--out", type=Path, default=None, help="run directory (required unless --resume)")
    p.add_argument("--force", action="store_true", help="overwrite a previous run in --out")
    p.add_argument("--query-timeout", type=float, default=10.0, help="seconds an advisee waits for advice")
    p.add_argument("--step-timeout", type=float, default=120.0,
                   help="seconds a node waits for an observation or for the experiences it announces")
    p.add_argument("--progress-timeout", type=float, default=600.0,
                   help="fail when no episode finishes for this many seconds")
    p.add_argument("--block", type=int, default=100, help="episodes per metrics block")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-record", action="store_true",
                   help="do not record the messages to record/<name>.mcap (read a record with kth replay)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="K",
                   help="every process writes its state (networks, replay buffer, counters) to checkpoints/ "
                        "after every K-th episode, atomically; the last two are kept (default: no checkpoints)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh config file (JSON5) for the router and every process, e.g. TLS and user/password "
                        "authentication for multi-host runs (docs/security.md)")
    add_learner_options(p)
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="go on with the run in DIR from its last complete checkpoint, with its own config "
                        "(the other options but --no-progress are ignored)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from launch.commands.sweep import collect_overrides

    try:
        if args.resume is not None:
            cfg = RunConfig.resume(args.resume)
            cfg.progress = not args.no_progress
        elif args.out is None:
            raise ConfigError("--out DIR is required (or --resume DIR)")
        else:
            cfg = RunConfig(args.scenario, args.method, args.episodes, args.seed, args.out, args.switch_episode,
                            args.run_id, args.listen, args.force, args.query_timeout, args.step_timeout, args.block,
                            not args.no_progress, args.progress_timeout, record=not args.no_record,
                            checkpoint_every=args.checkpoint_every)
            cfg.env_overrides, cfg.learner, cfg.transfer = collect_overrides(args)
            cfg.zenoh_config = str(args.zenoh_config) if args.zenoh_config is not None else None
        cfg.validate()
    except ConfigError as exc:
        print(f"kth run: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    from launch.run.launcher import Launcher

    return Launcher(cfg).run()


def standalone(argv: list[str] | None = None) -> int:
    """``python -m launch.run ...`` is ``kth run ...`` (without the other subcommands)."""
    parser = argparse.ArgumentParser(prog="kth")
    register(parser.add_subparsers(dest="command", required=True))
    return main(parser.parse_args(["run"] + (sys.argv[1:] if argv is None else list(argv))))
