"""The figures of ``kth report`` beyond the summaries: paired differences against a baseline method or a
reference dir, transfer messages by phase, and the IQM across scenarios (:mod:`launch.sweep.stats`)."""

from __future__ import annotations

import json
from pathlib import Path

from launch.report.load import load_summaries


#: The per-seed figures the statistics are of: (summary key of the mean, per_seed key, column title).
FIGURES = (("success_mean", "success", "success"), ("final_success_mean", "final_success", "final"),
           ("eval_success_final", "eval_success_final", "greedy final"),
           ("eval_success_auc", "eval_success_auc", "greedy area"))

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

def report_json(table: dict[str, dict[str, dict]], paired: dict | None, baseline: str | None, across: dict) -> dict:
    """What ``kth report --json`` prints: per scenario the methods' summary entries and paired figures."""
    from launch.sweep import stats

    scenarios = {s: {"methods": methods} | ({"paired": paired[s]} if paired is not None else {})
                 for s, methods in table.items()}
    return {"scenarios": scenarios, "baseline": baseline, "across_scenarios": across, "statistics": stats.DESCRIPTION}


def holm_family(paired: dict | None, against: dict | None, figure: str = "success") -> list[dict]:
    """Every paired comparison of ``figure`` the report makes (against the baseline method, then against the
    reference dir), each with its Holm-Bonferroni adjusted p over all of them (:func:`launch.sweep.stats.holm`)."""
    from launch.sweep import stats

    rows = [{"comparison": f"{scenario}: {method} - baseline", **f[figure]}
            for scenario, methods in (paired or {}).items() for method, f in methods.items() if figure in f]
    rows += [{"comparison": f"{d}: {method} - the same method of --against", **f[figure]}
             for d, methods in (against or {}).items() for method, f in methods.items() if figure in f]
    rows = [r for r in rows if r["p_value"] is not None]
    for r, adjusted in zip(rows, stats.holm([r["p_value"] for r in rows])):
        r["p_holm"] = adjusted
    return rows
