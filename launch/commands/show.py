"""``kth show``: print the MNT layout of one (scenario, seed, episode), optionally as a PNG."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth show``."""
    parser = subparsers.add_parser(
        "show",
        help="print the MNT layout of a scenario, seed and episode (optionally as a PNG)",
        description="Print the layout that episode K of a seed draws (the same one the sweep engine, "
        "the env server and env_server.mnt.parallel_env(...).reset(seed=S, options={'episode': K}) use).",
    )
    parser.add_argument("--scenario", default="3a5m", help="3a5m, 5a10m, 10a5m or 15a3m (default 3a5m)")
    parser.add_argument("--seed", type=int, default=0, help="layout seed (default 0)")
    parser.add_argument("--episode", type=int, default=0, help="episode number under that seed (default 0)")
    parser.add_argument("--png", metavar="FILE", help="also write the picture to FILE")
    parser.add_argument("--size", type=int, help="override the field size")
    parser.add_argument("--n-mines", type=int, help="override the number of mines")
    parser.add_argument("--obs", action="store_true", help="also print every agent's observation and action mask")
    parser.add_argument("--ascii", action="store_true", help="plain ASCII bearings instead of arrows")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from env_server import render
    from env_server.mnt_core import MNTBatch, scenario_config

    overrides = {k: v for k, v in (("size", args.size), ("n_mines", args.n_mines)) if v is not None}
    try:
        config = scenario_config(args.scenario, **overrides)
    except (TypeError, ValueError) as exc:
        print(f"kth show: {exc}", file=sys.stderr)
        return 2
    if args.episode < 0:
        print("kth show: --episode must be >= 0", file=sys.stderr)
        return 2
    batch = MNTBatch(config, 1)
    batch.reset([args.seed], args.episode)
    title = f"{config.name}  seed {args.seed}  episode {args.episode}"
    ascii_only = args.ascii or not _can_print_arrows()
    print(render.text(batch, 0, title=title, ascii_only=ascii_only))
    if args.obs:
        obs, mask = batch.observe()[0], batch.action_mask()[0]
        n_sonar = 2 if config.agent_sonar else 1
        with np.printoptions(precision=3, suppress=True, linewidth=200):
            for i in range(config.n_agents):
                print(f"agent_{i}: mine sonar {obs[i, :5]}", end="")
                if n_sonar == 2:
                    print(f"  agent sonar {obs[i, 10:15]}", end="")
                print(f"  target bearing {int(obs[i, -8:].argmax())}  mask {mask[i].astype(int)}")
    if args.png:
        render.png(batch, 0, args.png, title=title)
        print(f"wrote {args.png}")
    return 0


def _can_print_arrows() -> bool:
    try:
        "↑↗→↘↓↙←↖".encode(sys.stdout.encoding or "ascii")
    except (UnicodeEncodeError, LookupError):
        return False
    return True
