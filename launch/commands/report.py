"""``kth report``: the paper's Table 1 layout (methods x scenarios, mean success rate +- std) from sweep dirs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


#: The paper's Table 1 (average success rate over training, 30 runs), for reference columns.
PAPER_TABLE_1 = {
    "3a5m": {"kt-hybrid": 81.03, "metl-es": 77.09, "etl": 73.45, "idqn": 57.39},
    "5a10m": {"kt-hybrid": 69.41, "metl-es": 65.45, "etl": 63.60, "idqn": 55.29},
    "10a5m": {"kt-hybrid": 49.46, "metl-es": 48.58, "etl": 44.94, "idqn": 39.87},
    "15a3m": {"kt-hybrid": 37.70, "metl-es": 36.62, "etl": 34.45, "idqn": 30.31},
}


def load_summaries(dirs: list[Path]) -> dict[str, dict[str, dict]]:
    """scenario -> method -> summary entry, from each dir's summary.json."""
    table: dict[str, dict[str, dict]] = {}
    for d in dirs:
        path = Path(d) / "summary.json"
        if not path.exists():
            raise FileNotFoundError(f"{d}: no summary.json (is the sweep complete? `kth sweep --resume {d}`)")
        summary = json.loads(path.read_text())
        for method, entry in _methods(Path(d), summary).items():
            if method in table.setdefault(summary["scenario"], {}):
                raise ValueError(f"{d}: {summary['scenario']}/{method} appears in two dirs")
            table[summary["scenario"]][method] = entry
    return table


def _methods(d: Path, summary: dict) -> dict[str, dict]:
    """method -> summary entry of a sweep dir's summary.json, or of a ``kth run`` dir (one method, one
    seed, from its metrics.parquet, as a sweep summarises it)."""
    if summary.get("runtime") != "kth run":
        return summary["methods"]
    if not summary.get("ok"):
        raise ValueError(f"{d}: the run did not finish ({summary.get('failure')}); its summary.json has no results")
    import pyarrow.parquet as pq

    from launch.sweep import metrics

    return metrics.summarize(pq.read_table(d / "metrics.parquet"), summary["episodes"])


def load_partial(dirs: list[Path]):
    """Summaries of sweeps still running or stopped, over the episodes every method has finished.

    Returns (scenario -> method -> summary entry, the truncated per-block table, episodes covered).
    """
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc

    from launch.sweep import metrics

    parts = []
    for d in dirs:
        cfg_file = Path(d) / "config.json"
        if not cfg_file.exists():
            raise FileNotFoundError(f"{d}: no config.json (not a sweep dir)")
        cfg = json.loads(cfg_file.read_text())["config"]
        for method in cfg["methods"]:
            t = metrics.read_stream(Path(d) / "metrics" / f"{method}.arrows")
            blocks = np.asarray(t["block"])
            full = [b for b in np.unique(blocks) if (blocks == b).sum() == cfg["seeds"]]
            done = 0
            while done in full:
                done += 1
            parts.append((cfg, t, done))
    if not parts:
        raise ValueError("no methods found")
    blocks_done = min(done for _, _, done in parts)
    block = {cfg["block"] for cfg, _, _ in parts}
    if len(block) != 1 or blocks_done == 0:
        raise ValueError("the sweeps differ in --block, or some method has no finished block yet")
    episodes = blocks_done * block.pop()
    table: dict[str, dict[str, dict]] = {}
    kept = []
    for cfg, t, _ in parts:
        t = t.filter(pc.less(t["block"], blocks_done))
        kept.append(t)
        table.setdefault(cfg["scenario"], {}).update(metrics.summarize(t, episodes))
    return table, pa.concat_tables(kept), episodes


def markdown_table(table: dict[str, dict[str, dict]], with_paper: bool = True) -> str:
    """Methods as rows, scenarios as columns: ``mean % +- std`` (final-window rate beside it)."""
    scenarios = list(table)
    methods = list(dict.fromkeys(m for s in scenarios for m in table[s]))
    head = "| method | " + " | ".join(f"{s} success (final)" + (f" | {s} paper" if with_paper else "")
                                      for s in scenarios) + " |"
    sep = "|---|" + "---|" * (len(scenarios) * (2 if with_paper else 1))
    rows = [head, sep]
    for m in methods:
        cells = []
        for s in scenarios:
            e = table[s].get(m)
            cells.append("-" if e is None else
                         f"{100 * e['success_mean']:.2f} % ± {100 * e['success_std']:.2f} "
                         f"({100 * e['final_success_mean']:.2f} %)")
            if with_paper:
                p = PAPER_TABLE_1.get(s, {}).get(m)
                cells.append("-" if p is None else f"{p:.2f} %")
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    seeds = sorted({e["seeds"] for s in scenarios for e in table[s].values()})
    episodes = sorted({e["episodes"] for s in scenarios for e in table[s].values()})
    rows.append("")
    rows.append(f"Mean ± sample std over seeds of each run's success rate over the whole training; in brackets "
                f"the mean over the last 10 % of episodes. Seeds: {_join(seeds)}; episodes: {_join(episodes)}.")
    return "\n".join(rows)


def _join(values: list[int]) -> str:
    """``2``, ``10 or 30``: the distinct values of a column, for the footer."""
    return " or ".join(f"{v:,}" for v in values)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth report``."""
    p = subparsers.add_parser("report", help="Table 1 (methods x scenarios) as Markdown from sweep dirs",
                              description="Read summary.json of each sweep dir and print the paper's Table 1 "
                                          "layout: methods x scenarios, mean success rate ± std over seeds.")
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="complete sweep (or run) directories")
    p.add_argument("--out", type=Path, help="also write the Markdown to this file")
    p.add_argument("--plots", type=Path, metavar="DIR",
                   help="write success and message plots of all methods of one scenario together into DIR")
    p.add_argument("--no-paper", action="store_true", help="leave out the paper's numbers")
    p.add_argument("--partial", action="store_true",
                   help="sweeps still running or stopped: summarise the episodes every method has finished")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run ``kth report``."""
    partial = None
    try:
        if args.partial:
            table, partial, episodes = load_partial(args.dirs)
        else:
            table = load_summaries(args.dirs)
    except (FileNotFoundError, ValueError, KeyError, json.JSONDecodeError) as err:
        print(f"kth report: error: {err}", file=sys.stderr)
        return 2
    text = markdown_table(table, with_paper=not args.no_paper)
    if partial is not None:
        finished = all((Path(d) / "summary.json").exists() for d in args.dirs)
        why = "every sweep has finished" if finished else "the sweeps had not finished"
        text = f"**Partial**: the first {episodes} episodes of each run ({why}).\n\n" + text
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    if args.plots:
        if len(table) != 1:
            print("kth report: error: --plots needs dirs of one scenario", file=sys.stderr)
            return 2
        import pyarrow.parquet as pq

        from launch.sweep import metrics, plots

        args.plots.mkdir(parents=True, exist_ok=True)
        merged = metrics.write_parquet(
            [partial] if partial is not None else [pq.read_table(Path(d) / "metrics.parquet") for d in args.dirs],
            args.plots / "metrics.parquet")
        scenario = next(iter(table))
        seeds = sorted({e["seeds"] for e in table[scenario].values()})
        plots.plot_sweep(merged, args.plots, title=f"{scenario}, {'/'.join(map(str, seeds))} seeds")
    return 0
