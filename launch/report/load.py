"""Reading sweep and run dirs for ``kth report``: their summaries (complete or partial) and readings."""

from __future__ import annotations

import json
from pathlib import Path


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
        stale = any("per_seed" not in e or ("eval_success_final" in e and "eval_success_auc" not in e)
                    for e in methods.values())
        if stale and (Path(d) / "metrics.parquet").exists():
            methods = _resummarize(Path(d), methods)
        found += [(Path(d), summary["scenario"], method, entry) for method, entry in methods.items()]
    names = row_names([(d, scenario, method) for d, scenario, method, _ in found])
    table: dict[str, dict[str, dict]] = {}
    for d, scenario, method, entry in found:
        table.setdefault(scenario, {})[names[d, method]] = entry
    return table


def row_names(rows: list[tuple[Path, str, str]]) -> dict[tuple[Path, str], str]:
    """(dir, method) -> the name of its row (and curve): ``method``, or for a method run in several dirs of
    one scenario ``method [reading value, ...]`` by the readings off their defaults, with ``E = ...`` when
    their switch episodes differ, ``method [dir]`` when the dirs share both. ``rows``: (dir, scenario, method)
    of every method of every dir."""
    names = {}
    for d, scenario, method in rows:
        twins = [other for other, s, m in rows if (s, m) == (scenario, method)]
        name = method
        if len(twins) > 1:
            labels = [reading_label(t) for t in twins]
            switches = [_switch_of(t) for t in twins]
            if len(set(labels)) < len(labels) and len(set(switches)) > 1:
                labels = [f"{label}, E = {e}" for label, e in zip(labels, switches)]
            if len(set(labels)) < len(labels):
                labels = [str(t) for t in twins]
            name = f"{method} [{labels[twins.index(d)]}]"
        names[d, method] = name
    return names

def _switch_of(d: Path) -> int | str | None:
    """A dir's switch episode E from its config.json (an int, ``auto``, or None)."""
    cfg_file = Path(d) / "config.json"
    return json.loads(cfg_file.read_text())["config"].get("switch_episode") if cfg_file.exists() else None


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
    evals = pq.read_table(d / "eval.parquet") if (d / "eval.parquet").exists() else None
    return metrics.summarize(pq.read_table(d / "metrics.parquet"), episodes.pop(), evals=evals)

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

def _recorded(d: Path) -> tuple[dict | None, str | None, str]:
    """(the readings dir ``d`` recorded or None, its reading set's name or None, its scenario's name)."""
    path = Path(d) / ("summary.json" if (Path(d) / "summary.json").exists() else "config.json")
    saved = json.loads(path.read_text())
    config = saved.get("config", {})
    if "reading_set" not in config and path.name == "summary.json" and (Path(d) / "config.json").exists():
        config = json.loads((Path(d) / "config.json").read_text()).get("config", {})
    scenario = (saved.get("scenario") or config.get("scenario", "3a5m")).split("+")[0]  # a run's: "3a5m+n_mines=3"
    return saved.get("readings"), config.get("reading_set"), scenario


def readings_of(d: Path) -> tuple[dict, dict, str | None, bool]:
    """(the readings of dir ``d``, those of its reading set for its scenario, the set's name as recorded (None for
    a dir of a version that recorded none), whether the dir recorded its readings at all)."""
    from launch import reading_sets

    got, name, scenario = _recorded(d)
    recorded = got is not None
    if got is None:
        got = reading_sets.resolved(name or reading_sets.DEFAULT, scenario)
    base = reading_sets.resolved(name or reading_sets.closest(got, scenario), scenario)
    return got, base, name, recorded


def reading_label(d: Path) -> str:
    """Dir ``d``'s readings by set: ``immediate``, ``sparse-combination + etl_mutation 0``, ..."""
    from launch import reading_sets

    got, name, scenario = _recorded(d)
    return reading_sets.describe(got if got is not None else reading_sets.resolved(name or reading_sets.DEFAULT,
                                                                                   scenario), name, scenario)


def auto_switches(dirs: list[Path]) -> dict[str, dict[str, dict[str, list]]]:
    """dir -> method -> seed -> each agent's switch episode, for the methods of complete sweeps that switched by
    ``--switch-episode auto`` (their summary.json's ``switch_episodes``)."""
    out: dict[str, dict[str, dict[str, list]]] = {}
    for d in dirs:
        path = Path(d) / "summary.json"
        if not path.exists() or _switch_of(d) != "auto":
            continue
        for method, entry in json.loads(path.read_text())["methods"].items():
            if "switch_episodes" in entry:
                out.setdefault(str(d), {})[method] = entry["switch_episodes"]
    return out


def switch_episode(dirs: list[Path]) -> int | None:
    """KT-Hybrid's E from the dirs' config.json, when they agree on one (None if none has one, or several)."""
    found = {e for e in map(_switch_of, dirs) if isinstance(e, int)}  # not "auto": each agent's own (auto_switches)
    return found.pop() if len(found) == 1 else None


def curve_switches(dirs: list[Path], auto: dict[str, dict[str, dict[str, list]]]) -> dict[str, list[int]]:
    """Curve name (as :func:`name_curves` names it) -> the switch episode of every agent of every seed, of
    :func:`auto_switches` of ``dirs`` (``auto``); agents that never switched are left out."""
    summaries = {Path(d): json.loads((Path(d) / "summary.json").read_text()) for d in dirs}
    names = row_names([(d, s["scenario"], m) for d, s in summaries.items() for m in _methods(d, s)])
    return {names[Path(d), m]: sorted(e for row in seeds.values() for e in row if e is not None)
            for d, methods in auto.items() for m, seeds in methods.items()}


def name_curves(dirs: list[Path], tables: list) -> list:
    """The metrics ``tables`` of ``dirs`` (one each) with each method renamed as its row in the report
    (:func:`row_names`), so that a method of several dirs is a curve per dir in ``--plots``."""
    import pyarrow as pa

    rows = [(Path(d), json.loads((Path(d) / "summary.json").read_text())["scenario"], m)
            for d, t in zip(dirs, tables) for m in dict.fromkeys(t.column("method").to_pylist())]
    names = row_names(rows)
    return [t.set_column(t.schema.get_field_index("method"), "method",
                         pa.array([names[Path(d), m] for m in t.column("method").to_pylist()], pa.string()))
            for d, t in zip(dirs, tables)]
