"""The Markdown of ``kth report``: the paper's Table 1 layout, the readings of each dir, and the statistics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from launch.report.figures import FIGURES
from launch.report.load import reading_label, readings_of


#: The paper's Table 1 (average success rate over training, 30 runs), for reference columns.
PAPER_TABLE_1 = {
    "3a5m": {"kt-hybrid": 81.03, "metl-es": 77.09, "etl": 73.45, "idqn": 57.39},
    "5a10m": {"kt-hybrid": 69.41, "metl-es": 65.45, "etl": 63.60, "idqn": 55.29},
    "10a5m": {"kt-hybrid": 49.46, "metl-es": 48.58, "etl": 44.94, "idqn": 39.87},
    "15a3m": {"kt-hybrid": 37.70, "metl-es": 36.62, "etl": 34.45, "idqn": 30.31},
}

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

def readings_text(dirs: list[Path]) -> str:
    """One line per dir: its reading set and the readings (docs/spec.md section 6) its results were made with;
    a reading off its set is in bold. Results of a version that did not record them made today's defaults."""
    lines = ["Readings (docs/spec.md; the reading set first; **bold**: not the set's):"]
    for d in dirs:
        got, base, name, recorded = readings_of(d)
        cells = [f"**{k} {v}**" if v != base.get(k) else f"{k} {v}" for k, v in got.items() if v is not None]
        lines.append(f"- {d}: *{reading_label(d)}*" + ("" if name else " (set inferred)") + ": " + ", ".join(cells)
                     + ("" if recorded else " (not recorded: the defaults)"))
    return "\n".join(lines)

def switches_markdown(switches: dict[str, dict[str, dict[str, list]]]) -> str:
    """One line per (dir, method) of an automatic switch: the agents' switch episodes over seeds (median, range,
    those that never switched), then each seed's, agent by agent."""
    lines = ["", "### Switch episodes (--switch-episode auto: each agent's first episode of the Boosting phase)", ""]
    for d, methods in switches.items():
        for method, seeds in methods.items():
            found = [e for row in seeds.values() for e in row]
            done = sorted(e for e in found if e is not None)
            spread = (f"median {int(np.median(done)):,}, range {done[0]:,}-{done[-1]:,}" if done else "none switched")
            lines.append(f"- {d}, {method}: {spread}; never switched: {len(found) - len(done)} of {len(found)} agents. "
                         "By seed: " + "; ".join(f"{seed}: " + ", ".join("-" if e is None else f"{e}" for e in row)
                                                 for seed, row in seeds.items()))
    return "\n".join(lines)

def against_markdown(against: dict[str, dict[str, dict]], reference: Path) -> str:
    """One row per (dir, method): the paired difference of each figure against the same method in ``reference``."""
    keys = [f for f in FIGURES if any(f[1] in p for ms in against.values() for p in ms.values())]
    rows = ["", f"### Against the same method in {reference}, paired by seed", "",
            "| dir | " + _paired_header(keys), "|---|" + _paired_rule(keys)]
    rows += [f"| {d} | {method} | " + " | ".join(_paired_cells(p, keys)) + " |"
             for d, methods in against.items() for method, p in methods.items()]
    return "\n".join(rows)

def messages_markdown(figures: dict[str, dict[str, dict]]) -> str:
    """One row per (dir, method): transfer messages per episode in each window, mean [95 % CI] over seeds."""
    names = list(dict.fromkeys(w for ms in figures.values() for m in ms.values() for w in m))
    names.sort(key=lambda w: w == "all")  # the whole run last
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
    rows += ["", "E: the sweep's KT-Hybrid switch episode (every method of the sweep over the same episodes); all: "
                 "every episode of the run; a window holds the blocks that start in it (launch/sweep/phases.py)."]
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


def holm_markdown(rows: list[dict], figure: str = "success over training") -> str:
    """The Holm-Bonferroni table of :func:`launch.report.figures.holm_family`."""
    lines = [f"### Holm-Bonferroni over the {len(rows)} paired comparisons of {figure} above", "",
             "| comparison | difference, points [95 % CI] | p (paired t) | p, Holm | holds at 0.05 |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['comparison']} | {_pct(r['mean_diff'], r['diff_ci95'], sign=True)} | {r['p_value']:.2g} | "
                     f"{r['p_holm']:.2g} | {'yes' if r['p_holm'] <= 0.05 else 'no'} |")
    return "\n".join(lines)
