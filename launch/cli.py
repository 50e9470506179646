"""The ``kth`` command line: one subcommand per module in ``launch/``."""

from __future__ import annotations

import argparse
import importlib
import sys

#: Subcommand modules; each has ``register(subparsers)`` that adds its parser and sets ``func``.
COMMANDS = ("launch.commands.show", "launch.commands.bench", "launch.commands.sweep", "launch.commands.grid", "launch.commands.report", "launch.commands.run",
            "launch.commands.replay", "launch.commands.scale")


def version_text() -> str:
    """``kth <version>`` and the versions a result depends on most (what ``kth --version`` prints)."""
    from protocol.versions import versions

    v = versions()
    return f"kth {v['kth']} (python {v['python']}, torch {v['torch']}, eclipse-zenoh {v['eclipse-zenoh']})"


class _Version(argparse.Action):
    """``--version``: print :func:`version_text` and exit (read only when asked)."""

    def __init__(self, option_strings, dest, **kw) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print the version of kth and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(version_text())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The full ``kth`` parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="kth",
        description="Knowledge transfer for multi-agent RL on the Minefield Navigation Task.",
    )
    parser.add_argument("--version", action=_Version)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``kth`` console script; returns the exit status. Ctrl-C, SIGTERM and SIGHUP stop a
    command the same way (a sweep goes on from its last checkpoint with ``--resume``), also where SIGINT was
    inherited ignored (``kth scale &`` in a script), as the nodes and ``kth run`` do."""
    from protocol.stop_signals import handled, interrupt

    args = build_parser().parse_args(argv)
    try:
        with handled(interrupt):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
