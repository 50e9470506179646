"""``kth grid GRID.toml --out DIR [--ray [ADDRESS]]``: scenarios x methods x readings x seed ranges as sweeps.

The grid file (TOML)::

    scenarios = ["3a5m", "5a10m"]
    methods = ["idqn", "kt-hybrid"]      # each entry one sweep; "etl,metl-es" is one sweep of both
    seed-ranges = ["0-14", "15-29"]      # FIRST-LAST, inclusive, not overlapping
    dir = "{scenario}/{reading}/{methods}/seeds-{first}-{last}"   # the default

    [options]                            # every cell: any `kth sweep` option, without the dashes
    episodes = 2000
    block = 100

    [readings.default]                   # one table per reading (default: one reading, "default")
    [readings.lr-0.1]
    lr = 0.1
    methods = ["kt-hybrid"]              # optional: this reading's own methods (a reading that
                                         # changes one method need not re-run the others)

Every option key is parsed by the `kth sweep` parser itself, so any option the sweep has is a grid key.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from dataclasses import fields
from pathlib import Path

from launch.commands import sweep as sweep_command
from launch.commands.sweep import SweepCommand

_TOP_KEYS = {"scenarios", "methods", "seed-ranges", "dir", "options", "readings"}
DEFAULT_DIR = "{scenario}/{reading}/{methods}/seeds-{first}-{last}"
#: Destinations of `kth sweep` options that are not a reading: the grid's axes, and the run controls
#: (SweepCommand's fields and --ray), which the grid sets itself.
_NOT_OPTIONS = {"scenario", "methods", "seed", "seeds", "ray", "help"} | {f.name for f in fields(SweepCommand)}


class _Raising(argparse.ArgumentParser):
    """An argparse parser whose errors are ValueError (a grid cell's bad option), not an exit."""

    def error(self, message: str):
        raise ValueError(message)


def _sweep_parser() -> argparse.ArgumentParser:
    subparsers = _Raising(prog="kth").add_subparsers()
    sweep_command.register(subparsers)
    return subparsers.choices["sweep"]


def _argv(parser: argparse.ArgumentParser, options: dict, where: str) -> list[str]:
    """``--key value`` of each grid option, checked against the `kth sweep` parser's own options."""
    by_name = {o[2:]: a for a in parser._actions for o in a.option_strings if o.startswith("--")}
    argv = []
    for key, value in options.items():
        name = key.replace("_", "-")
        if name not in by_name or by_name[name].dest in _NOT_OPTIONS:
            raise ValueError(f"{where}: unknown option {key!r} (any `kth sweep` option but the grid's axes "
                             f"and run controls: {', '.join(sorted(_NOT_OPTIONS - {'help'}))})")
        if by_name[name].nargs == 0:  # a flag
            if not isinstance(value, bool):
                raise ValueError(f"{where}: {key} is a flag: true or false, got {value!r}")
            argv += [f"--{name}"] if value else []
        else:
            argv += [f"--{name}", ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    return argv


def _seed_range(text: str) -> tuple[int, int]:
    first, sep, last = str(text).partition("-")
    if not (sep and first.strip().isdigit() and last.strip().isdigit()) or int(last) < int(first):
        raise ValueError(f"seed-ranges: {text!r} is not FIRST-LAST with FIRST <= LAST")
    return int(first), int(last)


def _list(grid: dict, key: str, where: str = "") -> list:
    value = grid.get(key)
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{where}{key} must be a non-empty list of strings")
    return value


def load_cells(path: Path, out: Path):
    """The grid's cells, each a validated :class:`SweepConfig`; ValueError naming the first problem."""
    from launch.sweep.grid import Cell

    try:
        grid = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"cannot read {path}: {err}") from None
    unknown = set(grid) - _TOP_KEYS
    if unknown:
        raise ValueError(f"unknown key {sorted(unknown)[0]!r}; known: {', '.join(sorted(_TOP_KEYS))}")
    scenarios, method_sets = _list(grid, "scenarios"), _list(grid, "methods")
    ranges = [_seed_range(r) for r in _list(grid, "seed-ranges")]
    ordered = sorted(ranges)
    for (a0, a1), (b0, b1) in zip(ordered, ordered[1:]):
        if b0 <= a1:
            raise ValueError(f"seed-ranges {a0}-{a1} and {b0}-{b1} overlap")
    listed = [m.strip() for entry in method_sets for m in entry.split(",")]
    twice = {m for m in listed if listed.count(m) > 1}
    if twice:
        raise ValueError(f"method {sorted(twice)[0]!r} is in two entries of methods")
    readings = grid.get("readings", {"default": {}})
    shared = grid.get("options", {})
    if not isinstance(shared, dict) or not isinstance(readings, dict) or not readings or \
            not all(isinstance(r, dict) for r in readings.values()):
        raise ValueError("options must be a table and readings a table of tables")
    template = grid.get("dir", DEFAULT_DIR)
    parser = _sweep_parser()
    cells = []
    for scenario in scenarios:
        for reading, opts in readings.items():
            opts = dict(opts)
            own = _list(opts, "methods", f"readings.{reading}.") if "methods" in opts else method_sets
            opts.pop("methods", None)
            extra = _argv(parser, shared, "options") + _argv(parser, opts, f"readings.{reading}")
            for methods in own:
                for first, last in ranges:
                    argv = ["--scenario", scenario, "--methods", methods, "--seed", str(first),
                            "--seeds", str(last - first + 1), *extra]
                    where = f"cell {scenario} / {reading} / {methods} / {first}-{last}"
                    try:
                        cfg = sweep_command.config_from_args(parser.parse_args(argv))
                        cfg.validate()
                        name = template.format(scenario=scenario, reading=reading,
                                               methods=methods.replace(",", "+"), first=first, last=last)
                    except (ValueError, TypeError, KeyError) as err:
                        raise ValueError(f"{where}: {err}") from None
                    cells.append(Cell(name, scenario, reading, methods, cfg, Path(out) / name))
    return cells


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth grid``."""
    p = subparsers.add_parser(
        "grid", help="a grid of sweeps (scenarios x methods x readings x seed ranges) from a TOML file",
        description="Run every cell of GRID.toml as its own resumable `kth sweep` dir under --out, at most as "
                    "many at once as there are CPUs (the usable cores, or the Ray cluster's), then print one "
                    "report over all. Run it again to continue; complete cells are skipped.")
    p.add_argument("grid", type=Path, metavar="GRID.toml")
    p.add_argument("--out", type=Path, required=True, help="directory of the grid's sweep dirs and report.md")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run on Ray: alone, a Ray started on this machine; HOST:PORT, the running cluster there")
    p.add_argument("--force", action="store_true", help="start every cell anew, overwriting its dir")
    p.add_argument("--checkpoint-minutes", type=float, default=10.0, help="each sweep checkpoints at least this often")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                   help="write each block's scalars to DIR/<cell>/<method> as it ends, for tensorboard --logdir DIR "
                        "(the tensorboard extra)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``kth grid``."""
    from launch.sweep.backends import BackendError, open_backend
    from launch.sweep.grid import check_dirs, grid_report, run_grid
    from launch.sweep.runner import SweepDirError
    from launch.tensorboard_scalars import check_writer

    try:
        if args.tensorboard is not None:
            check_writer()
        cells = load_cells(args.grid, args.out)
        check_dirs(cells, args.force)
        backend = open_backend(args.ray, spawn=True)
    except (ValueError, SweepDirError, BackendError) as err:
        print(f"kth grid: error: {err}", file=sys.stderr)
        return 2
    try:
        print(f"{len(cells)} sweeps ({sum(c.state == 'complete' for c in cells)} complete) on "
              f"{backend.cpus} CPUs ({args.ray and 'ray ' + args.ray or 'local processes'})", file=sys.stderr)
        status = run_grid(cells, backend, args.checkpoint_minutes, progress=not args.no_progress,
                          tensorboard=args.tensorboard)
    finally:
        backend.close()
    if status == "failed":
        for c in cells:
            if c.error:
                print(f"kth grid: error: {c.name}: {c.error}", file=sys.stderr)
        print(f"finished blocks are on disk; continue with: kth grid {args.grid} --out {args.out}", file=sys.stderr)
        return 1
    if status == "stopped":
        print(f"stopped; continue with: kth grid {args.grid} --out {args.out}", file=sys.stderr)
        return 130
    text = grid_report(cells)
    (args.out / "report.md").write_text(text + "\n")
    print(text)
    return 0
