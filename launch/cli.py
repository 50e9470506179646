"""The ``kth`` command line: one subcommand per module in ``launch/``."""

from __future__ import annotations

import argparse
import importlib
import sys

#: Subcommand modules; each has ``register(subparsers)`` that adds its parser and sets ``func``.
COMMANDS = ("launch.commands.show", "launch.commands.bench", "launch.commands.sweep", "launch.commands.grid", "launch.commands.report", "launch.commands.run",
            "launch.commands.replay", "launch.commands.scale")


def build_parser() -> argparse.ArgumentParser:
    """The full ``kth`` parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="kth",
        description="Knowledge transfer for multi-agent RL on the Minefield Navigation Task.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``kth`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
