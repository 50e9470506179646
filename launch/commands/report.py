"""``kth report``: the paper's Table 1 layout (methods x scenarios, mean success rate +- std) from sweep dirs,
then the statistics of :mod:`launch.sweep.stats`: mean and IQM with 95 % CIs per method, paired differences
against a ``--baseline`` or the same method in a reference dir, transfer messages by phase, and the IQM across
scenarios with a stratified bootstrap (Markdown, or ``--json``). The pieces are in :mod:`launch.report`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from launch.report.figures import (across_scenarios, against_figures, holm_family, messages_figures, paired_figures,
                                   report_json)
from launch.report.load import (auto_switches, curve_switches, load_partial, load_summaries, name_curves,
                                switch_episode)
from launch.report.markdown import (against_markdown, holm_markdown, markdown_table, messages_markdown,
                                    readings_text, statistics_markdown, switches_markdown)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth report``."""
    p = subparsers.add_parser("report", help="Table 1 (methods x scenarios) as Markdown from sweep dirs",
                              description="Read summary.json of each sweep dir and print the paper's Table 1 "
                                          "layout: methods x scenarios, mean success rate ± std over seeds.")
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="complete sweep (or run) directories")
    p.add_argument("--out", type=Path, help="also write the Markdown to this file")
    p.add_argument("--plots", type=Path, metavar="DIR",
                   help="write success and message plots of all methods of one scenario together into DIR, with "
                        "the merged tables they are drawn from (metrics.parquet, and eval.parquet where evaluated)")
    p.add_argument("--no-paper", action="store_true", help="leave out the paper's numbers")
    p.add_argument("--partial", action="store_true",
                   help="sweeps still running or stopped: summarise the episodes every method has finished")
    p.add_argument("--baseline", metavar="METHOD", default=None,
                   help="also compare every method with METHOD, paired by seed (difference, 95 %% CI, wins, "
                        "probability of improvement)")
    p.add_argument("--against", type=Path, metavar="REF_DIR", default=None,
                   help="also compare every method of each DIR with the same method in REF_DIR, paired by seed "
                        "(a readings study: each DIR one reading off REF_DIR's defaults, on the same seeds)")
    p.add_argument("--messages", action="store_true",
                   help="also the transfer messages per episode of each method in the first and last 10 %% of "
                        "training and, in a sweep with kt-hybrid, before and from its switch episode E")
    p.add_argument("--holm", action="store_true",
                   help="also correct the paired comparisons of success over training (--baseline, --against) "
                        "for their number: Holm-Bonferroni adjusted p-values over all of them")
    p.add_argument("--json", action="store_true",
                   help="print (and --out write) the figures as JSON instead of Markdown")
    p.set_defaults(func=main)

def main(args: argparse.Namespace) -> int:
    """Run ``kth report``."""
    partial = partial_evals = None
    try:
        if args.partial:
            table, partial, partial_evals, episodes = load_partial(args.dirs)
        else:
            table = load_summaries(args.dirs)
        paired = paired_figures(table, args.baseline) if args.baseline is not None else None
        across = across_scenarios(table)
        against = against_figures(args.dirs, args.against) if args.against is not None else None
        messages = messages_figures(args.dirs) if args.messages else None
        holm = holm_family(paired, against) if args.holm else None
        switches = auto_switches(args.dirs)
    except (FileNotFoundError, ValueError, KeyError, json.JSONDecodeError) as err:
        print(f"kth report: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        doc = report_json(table, paired, args.baseline, across)
        if partial is not None:
            doc["partial_episodes"] = episodes
        if against is not None:
            doc["against"] = {"reference": str(args.against), "dirs": against}
        if messages is not None:
            doc["messages_by_phase"] = messages
        if switches:
            doc["switch_episodes"] = switches
        if holm is not None:
            doc["holm"] = holm
        text = json.dumps(doc, indent=2)
    else:
        text = markdown_table(table, with_paper=not args.no_paper) + "\n\n" + readings_text(args.dirs)
        if switches:
            text += "\n" + switches_markdown(switches)
        text += "\n" + statistics_markdown(table, paired, args.baseline, across)
        if against is not None:
            text += "\n" + against_markdown(against, args.against)
        if messages is not None:
            text += "\n" + messages_markdown(messages)
        if holm is not None:
            text += "\n\n" + holm_markdown(holm)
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
        if partial is not None:
            tables, evals = [partial], [partial_evals]
        else:  # each method's curve named as its row (a method of several dirs: one curve per dir)
            tables = name_curves(args.dirs, [pq.read_table(Path(d) / "metrics.parquet") for d in args.dirs])
            with_evals = [d for d in args.dirs if (Path(d) / "eval.parquet").exists()]
            evals = name_curves(with_evals, [pq.read_table(Path(d) / "eval.parquet") for d in with_evals])
        merged = metrics.write_parquet(tables, args.plots / "metrics.parquet")
        evals = metrics.write_parquet(evals, args.plots / "eval.parquet", metrics.EVAL_SCHEMA) if evals else None
        scenario = next(iter(table))
        seeds = sorted({e["seeds"] for e in table[scenario].values()})
        plots.plot_sweep(merged, args.plots, title=f"{scenario}, {'/'.join(map(str, seeds))} seeds",
                         switch_episode=switch_episode(args.dirs), evals=evals,
                         switches=None if partial is not None else curve_switches(args.dirs, switches))
    return 0
