"""``kth report``: the paper's Table 1 layout (methods x scenarios, mean success rate +- std) from sweep dirs,
then the statistics of :mod:`launch.sweep.stats`: mean and IQM with 95 % CIs per method, paired differences
against a ``--baseline``, and the IQM across scenarios with a stratified bootstrap (Markdown, or ``--json``)."""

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
    """scenario -> method -> summary entry, from each dir's summary.json.

    A method run in several dirs of one scenario is one row per dir, named ``method [reading value, ...]``
    by the readings off their defaults (a readings study), or ``method [dir]`` when the dirs share them. A summary
    written before the statistics existed (no ``per_seed``) is summarised again from the dir's
    ``metrics.parquet`` when there is one, so that its intervals and paired figures can be shown.
    """
    found: list[tuple[Path, str, str, dict]] = []
    for d in dirs:
        path = Path(d) / "summary.json"
        if not path.exists():
            raise FileNotFoundError(f"{d}: no summary.json (is the sweep complete? `kth sweep --resume {d}`)")
        summary = json.loads(path.read_text())
        methods = _methods(Path(d), summary)
        if any("per_seed" not in e for e in methods.values()) and (Path(d) / "metrics.parquet").exists():
            methods = _resummarize(Path(d), methods)
        found += [(Path(d), summary["scenario"], method, entry) for method, entry in methods.items()]
    table: dict[str, dict[str, dict]] = {}
    for d, scenario, method, entry in found:
        twins = [other for other, s, m, _ in found if (s, m) == (scenario, method)]
        name = method
        if len(twins) > 1:
            labels = [", ".join(f"{k} {v}" for k, v in off_default(t).items()) or "defaults" for t in twins]
            if len(set(labels)) < len(labels):  # the same readings (another E, say): the dirs name them
                labels = [str(t) for t in twins]
            name = f"{method} [{labels[twins.index(d)]}]"
        table.setdefault(scenario, {})[name] = entry
    return table


def _methods(d: Path, summary: dict) -> dict[str, dict]:
    """method -> summary entry of a sweep dir's summary.json, or of a ``kth run`` dir (one method, one
    seed, from its metrics.parquet and eval.parquet, as a sweep summarises them)."""
    if summary.get("runtime") != "kth run":
        if "methods" not in summary:
            raise ValueError(f"{d}: summary.json holds no per-method results (not a kth sweep or run dir)")
        return summary["methods"]
    if not summary.get("ok"):
        raise ValueError(f"{d}: the run did not finish ({summary.get('failure')}); its summary.json has no results")
    import pyarrow.parquet as pq

    from launch.sweep import metrics

    evals = pq.read_table(d / "eval.parquet") if (d / "eval.parquet").exists() else None
    return metrics.summarize(pq.read_table(d / "metrics.parquet"), summary["episodes"], evals=evals)


def _resummarize(d: Path, methods: dict[str, dict]) -> dict[str, dict]:
    import pyarrow.parquet as pq

    from launch.sweep import metrics

    episodes = {e["episodes"] for e in methods.values()}
    if len(episodes) != 1:
        return methods
    return metrics.summarize(pq.read_table(d / "metrics.parquet"), episodes.pop())


def load_partial(dirs: list[Path]):
    """Summaries of sweeps still running or stopped, over the episodes every method has finished.

    Returns (scenario -> method -> summary entry, the truncated per-block table, the truncated greedy
    evaluation table, episodes covered).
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
            ev = metrics.read_stream(Path(d) / "metrics" / f"{method}.eval.arrows", metrics.EVAL_SCHEMA)
            blocks = np.asarray(t["block"])
            full = [b for b in np.unique(blocks) if (blocks == b).sum() == cfg["seeds"]]
            done = 0
            while done in full:
                done += 1
            parts.append((cfg, t, ev, done))
    if not parts:
        raise ValueError("no methods found")
    blocks_done = min(done for *_, done in parts)
    block = {cfg["block"] for cfg, *_ in parts}
    if len(block) != 1 or blocks_done == 0:
        raise ValueError("the sweeps differ in --block, or some method has no finished block yet")
    episodes = blocks_done * block.pop()
    table: dict[str, dict[str, dict]] = {}
    kept, kept_evals = [], []
    for cfg, t, ev, _ in parts:
        t = t.filter(pc.less(t["block"], blocks_done))
        ev = ev.filter(pc.less(ev["block"], blocks_done))  # an evaluation is written before its block's rows
        kept.append(t)
        kept_evals.append(ev)
        table.setdefault(cfg["scenario"], {}).update(metrics.summarize(t, episodes, evals=ev))
    return table, pa.concat_tables(kept), pa.concat_tables(kept_evals), episodes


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


def _readings(d: Path) -> tuple[dict, dict, bool]:
    """(the readings of dir ``d``, their defaults for its scenario, whether the dir recorded them)."""
    from agent_node.config import LearnerConfig, TransferConfig, readings
    from env_server.mnt_core import scenario_config

    path = Path(d) / ("summary.json" if (Path(d) / "summary.json").exists() else "config.json")
    saved = json.loads(path.read_text())
    scenario = saved.get("scenario") or saved.get("config", {}).get("scenario", "3a5m")
    default = readings(scenario_config(scenario), LearnerConfig(), TransferConfig())
    return saved.get("readings", default), default, "readings" in saved


def off_default(d: Path) -> dict:
    """The readings of dir ``d`` that are not their defaults."""
    got, default, _ = _readings(d)
    return {k: v for k, v in got.items() if v is not None and v != default.get(k)}


def readings_text(dirs: list[Path]) -> str:
    """One line per dir: the readings (docs/spec.md section 6) its results were made with; a reading
    off its default is in bold. Results of a version that did not record them made today's defaults."""
    lines = ["Readings (docs/spec.md; **bold**: not the default):"]
    for d in dirs:
        got, default, recorded = _readings(d)
        cells = [f"**{k} {v}**" if v != default.get(k) else f"{k} {v}" for k, v in got.items() if v is not None]
        lines.append(f"- {d}: " + ", ".join(cells) + ("" if recorded else " (not recorded: the defaults)"))
    return "\n".join(lines)


#: The per-seed figures the statistics are of: (summary key of the mean, per_seed key, column title).
FIGURES = (("success_mean", "success", "success"), ("final_success_mean", "final_success", "final"),
           ("eval_success_final", "eval_success_final", "greedy final"))


def _present(entries, key: str) -> bool:
    return any(key in e.get("per_seed", {}) for e in entries)


def paired_figures(table: dict[str, dict[str, dict]], baseline: str) -> dict[str, dict[str, dict]]:
    """scenario -> method -> figure -> :func:`launch.sweep.stats.paired` of the method against ``baseline``.

    ValueError when the baseline is missing from a scenario or its seeds do not match a method's.
    """

    out: dict[str, dict[str, dict]] = {}
    for scenario, methods in table.items():
        base = methods.get(baseline)
        if base is None:
            raise ValueError(f"--baseline {baseline} is not among the methods of {scenario} ({', '.join(methods)})")
        if "per_seed" not in base:
            raise ValueError(f"{scenario}/{baseline}: no per-seed results (a summary without metrics.parquet)")
        out[scenario] = {method: _paired_entry(e, base, f"{scenario}: {method} against {baseline}")
                         for method, e in methods.items() if method != baseline}
    return out


def _paired_entry(e: dict, base: dict, what: str) -> dict[str, dict]:
    """figure -> :func:`launch.sweep.stats.paired` of summary entry ``e`` against ``base``, for the figures both have."""
    from launch.sweep import stats

    if "per_seed" not in e:
        raise ValueError(f"{what}: no per-seed results (a summary without metrics.parquet)")
    figures = {}
    for _, key, _ in FIGURES:
        if key in e["per_seed"] and key in base["per_seed"]:
            try:
                figures[key] = stats.paired(e["per_seed"][key], e["per_seed"]["seed"],
                                            base["per_seed"][key], base["per_seed"]["seed"])
            except stats.PairingError as err:
                raise ValueError(f"{what}: {err}") from None
    return figures


def against_figures(dirs: list[Path], reference: Path) -> dict[str, dict[str, dict]]:
    """dir -> method -> figure -> paired figures of the method in dir against the same method in ``reference``
    (a readings study: each dir one reading off the defaults of ``reference``, on the same seeds)."""
    ref = load_summaries([reference])
    out: dict[str, dict[str, dict]] = {}
    for d in dirs:
        if Path(d).resolve() == Path(reference).resolve():
            continue
        for scenario, methods in load_summaries([d]).items():
            base = ref.get(scenario, {})
            for method, e in methods.items():
                if method not in base:
                    raise ValueError(f"--against {reference}: it holds no {scenario}/{method} to pair {d} with")
                if "per_seed" not in base[method]:
                    raise ValueError(f"--against {reference}: no per-seed results for {method}")
                out.setdefault(str(d), {})[method] = _paired_entry(e, base[method], f"{d}: {method} against {reference}")
    return out


def against_markdown(against: dict[str, dict[str, dict]], reference: Path) -> str:
    """One row per (dir, method): the paired difference of each figure against the same method in ``reference``."""
    keys = [f for f in FIGURES if any(f[1] in p for ms in against.values() for p in ms.values())]
    rows = ["", f"### Against the same method in {reference}, paired by seed", "",
            "| dir | " + _paired_header(keys), "|---|" + _paired_rule(keys)]
    rows += [f"| {d} | {method} | " + " | ".join(_paired_cells(p, keys)) + " |"
             for d, methods in against.items() for method, p in methods.items()]
    return "\n".join(rows)


def messages_figures(dirs: list[Path]) -> dict[str, dict[str, dict]]:
    """dir -> method -> window -> :func:`launch.sweep.phases.messages_per_episode` (complete sweep dirs)."""
    import pyarrow.parquet as pq

    from launch.sweep import phases

    out: dict[str, dict[str, dict]] = {}
    for d in dirs:
        path = Path(d) / "metrics.parquet"
        if not path.exists():
            raise FileNotFoundError(f"{d}: no metrics.parquet (--messages needs complete sweep dirs)")
        cfg = json.loads((Path(d) / "config.json").read_text())["config"]
        table = pq.read_table(path)
        for method in cfg["methods"]:
            switch = cfg.get("switch_episode")  # KT-Hybrid's E; every method of the sweep over the same episodes
            out.setdefault(str(d), {})[method] = {
                name: phases.messages_per_episode(table, method, a, b)
                for name, (a, b) in phases.windows(cfg["episodes"], switch).items()}
    return out


def messages_markdown(figures: dict[str, dict[str, dict]]) -> str:
    """One row per (dir, method): transfer messages per episode in each window, mean [95 % CI] over seeds."""
    names = list(dict.fromkeys(w for ms in figures.values() for m in ms.values() for w in m))
    rows = ["", "### Transfer messages per episode by phase (all kinds, mean over seeds [95 % CI])", "",
            "| dir | method | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for d, methods in figures.items():
        for method, w in methods.items():
            cells = []
            for name in names:
                f = w.get(name)
                ci = f and f["ci95"]
                cells.append("-" if f is None else f"{f['mean']:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""))
            rows.append(f"| {d} | {method} | " + " | ".join(cells) + " |")
    rows += ["", "E: the sweep's KT-Hybrid switch episode (every method of the sweep over the same episodes); a "
                 "window holds the blocks that start in it "
                 "(launch/sweep/phases.py)."]
    return "\n".join(rows)


def _paired_header(keys) -> str:
    """The method column and, per figure, the columns of :func:`_paired_cells` (a Markdown header row)."""
    return "method | " + " | ".join(f"{t} difference, points [95 % CI] | wins | P(improvement)"
                                    for _, _, t in keys) + " |"


def _paired_rule(keys) -> str:
    return "---|" + "---|---|---|" * len(keys)


def _paired_cells(p: dict, keys) -> list[str]:
    """Per figure of ``keys``: the paired difference with its CI, the wins and P(improvement) ("-" when absent)."""
    cells = []
    for _, key, _ in keys:
        f = p.get(key)
        cells += ["-", "-", "-"] if f is None else [
            _pct(f["mean_diff"], f["diff_ci95"], sign=True), f"{f['wins']}/{f['seeds']}", f"{f['prob_improvement']:.2f}"]
    return cells


def across_scenarios(table: dict[str, dict[str, dict]]) -> dict[str, dict[str, dict]]:
    """method -> figure -> :func:`launch.sweep.stats.stratified_iqm` over every scenario the method ran in
    (only with two or more scenarios)."""
    from launch.sweep import stats

    if len(table) < 2:
        return {}
    out: dict[str, dict[str, dict]] = {}
    for method in dict.fromkeys(m for s in table.values() for m in s):
        entries = [s[method] for s in table.values() if method in s and "per_seed" in s[method]]
        if len(entries) < 2:
            continue
        out[method] = {key: stats.stratified_iqm([e["per_seed"][key] for e in entries])
                       for _, key, _ in FIGURES if all(key in e["per_seed"] for e in entries)}
    return out


def _pct(v: float | None, ci: list[float] | None = None, sign: bool = False) -> str:
    if v is None:
        return "-"
    text = f"{100 * v:+.2f}" if sign else f"{100 * v:.2f}"
    return text if ci is None else f"{text} [{100 * ci[0]:.2f}, {100 * ci[1]:.2f}]"


def statistics_markdown(table: dict[str, dict[str, dict]], paired: dict | None, baseline: str | None,
                        across: dict) -> str:
    """Per scenario: mean and IQM with 95 % CIs; paired differences against the baseline; IQM across scenarios."""
    rows: list[str] = []
    for scenario, methods in table.items():
        figures = [f for f in FIGURES if any(f[0] in e for e in methods.values())]
        rows += ["", f"### {scenario}: mean and IQM over seeds, % [95 % CI]", "",
                 "| method | " + " | ".join(f"{t} mean | {t} IQM" for _, _, t in figures) + " |",
                 "|---|" + "---|---|" * len(figures)]
        for method, e in methods.items():
            cells = []
            for mean_key, key, _ in figures:
                cells.append(_pct(e.get(mean_key), e.get(f"{key}_ci95")))
                cells.append(_pct(e.get(f"{key}_iqm"), e.get(f"{key}_iqm_ci95")))
            rows.append(f"| {method} | " + " | ".join(cells) + " |")
        if paired is not None:
            keys = [f for f in FIGURES if any(f[1] in p for p in paired[scenario].values())]
            rows += ["", f"### {scenario}: paired by seed against {baseline}", "",
                     "| " + _paired_header(keys), "|" + _paired_rule(keys)]
            rows += [f"| {method} | " + " | ".join(_paired_cells(p, keys)) + " |"
                     for method, p in paired[scenario].items()]
    if across:
        keys = [f for f in FIGURES if any(f[1] in a for a in across.values())]
        rows += ["", f"### Across {len(table)} scenarios: IQM of all runs, % [95 % CI, stratified bootstrap]", "",
                 "| method | runs | " + " | ".join(f"{t} IQM" for _, _, t in keys) + " |",
                 "|---|---|" + "---|" * len(keys)]
        for method, a in across.items():
            runs = next(iter(a.values()))["runs"]
            rows.append(f"| {method} | {runs} | " + " | ".join(
                _pct(a[key]["iqm"], a[key]["iqm_ci95"]) if key in a else "-" for _, key, _ in keys) + " |")
    rows += ["", "Mean: t interval over seeds; IQM (interquartile mean, scipy.stats.trim_mean 0.25): percentile "
                 "bootstrap over seeds; paired: t interval of the per-seed differences, wins = seeds where the "
                 "method is higher, P(improvement) = P(a run of the method beats a run of the baseline) over all "
                 "pairs, ties one half; across scenarios: runs resampled within each scenario. Bootstrap: "
                 "scipy.stats.bootstrap, fixed seed (launch/sweep/stats.py)."]
    return "\n".join(rows)


def report_json(table: dict[str, dict[str, dict]], paired: dict | None, baseline: str | None, across: dict) -> dict:
    """What ``kth report --json`` prints: per scenario the methods' summary entries and paired figures."""
    from launch.sweep import stats

    scenarios = {s: {"methods": methods} | ({"paired": paired[s]} if paired is not None else {})
                 for s, methods in table.items()}
    return {"scenarios": scenarios, "baseline": baseline, "across_scenarios": across, "statistics": stats.DESCRIPTION}


def _switch_episode(dirs: list[Path]) -> int | None:
    """KT-Hybrid's E from the dirs' config.json (the first that has one)."""
    for d in dirs:
        cfg_file = Path(d) / "config.json"
        if cfg_file.exists():
            e = json.loads(cfg_file.read_text())["config"].get("switch_episode")
            if e is not None:
                return e
    return None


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
    p.add_argument("--baseline", metavar="METHOD", default=None,
                   help="also compare every method with METHOD, paired by seed (difference, 95 %% CI, wins, "
                        "probability of improvement)")
    p.add_argument("--against", type=Path, metavar="REF_DIR", default=None,
                   help="also compare every method of each DIR with the same method in REF_DIR, paired by seed "
                        "(a readings study: each DIR one reading off REF_DIR's defaults, on the same seeds)")
    p.add_argument("--messages", action="store_true",
                   help="also the transfer messages per episode of each method in the first and last 10 %% of "
                        "training and, in a sweep with kt-hybrid, before and from its switch episode E")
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
        text = json.dumps(doc, indent=2)
    else:
        text = markdown_table(table, with_paper=not args.no_paper) + "\n\n" + readings_text(args.dirs)
        text += "\n" + statistics_markdown(table, paired, args.baseline, across)
        if against is not None:
            text += "\n" + against_markdown(against, args.against)
        if messages is not None:
            text += "\n" + messages_markdown(messages)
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
        evals = [partial_evals] if partial is not None else [
            pq.read_table(Path(d) / "eval.parquet") for d in args.dirs if (Path(d) / "eval.parquet").exists()]
        evals = metrics.write_parquet(evals, args.plots / "eval.parquet", metrics.EVAL_SCHEMA) if evals else None
        scenario = next(iter(table))
        seeds = sorted({e["seeds"] for e in table[scenario].values()})
        plots.plot_sweep(merged, args.plots, title=f"{scenario}, {'/'.join(map(str, seeds))} seeds",
                         switch_episode=_switch_episode(args.dirs), evals=evals)
    return 0
