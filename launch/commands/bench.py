"""``kth bench ...``: throughput benchmarks that print figures and write JSON."""

from __future__ import annotations

import argparse
import importlib

#: Benchmark modules; each has ``register(subparsers)`` adding one ``kth bench NAME`` parser.
BENCHES = ("launch.bench.env", "launch.bench.sweep", "launch.bench.run", "launch.bench.grid")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench`` and its benchmarks."""
    parser = subparsers.add_parser(
        "bench", help="measure throughput (figures printed and written as JSON)",
        description="Benchmarks. Each measures ratios within one run, since shared machines are noisy.",
    )
    benches = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name in BENCHES:
        importlib.import_module(name).register(benches)
