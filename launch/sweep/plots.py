"""The figures of a sweep, a run and ``kth report --plots``, in the manner of the paper's Figures 4 and 5: the
mean over seeds per block, with a band of its 95 % confidence interval (t interval over seeds,
:func:`launch.sweep.stats.mean_ci95_columns`), and KT-Hybrid's switch episode E as a vertical line. A curve
of one seed (a ``kth run``) has no interval, and the axis says so."""

from __future__ import annotations

import threading
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.compute as pc  # noqa: E402

from agent_node.accounting import TRANSFER_KINDS  # noqa: E402
from agent_node.methods import METHOD_NAMES, switching_methods  # noqa: E402
from launch.sweep.stats import mean_ci95_columns  # noqa: E402

#: One colour per method, the same in every figure.
COLORS = dict(zip(METHOD_NAMES, plt.get_cmap("tab10").colors))
SWITCHING = switching_methods(METHOD_NAMES)  # the methods whose curves a switch episode line belongs to


#: One figure at a time: pyplot and its text parsing are not thread-safe (kth grid runs sweeps in threads).
_DRAWING = threading.Lock()


def _curves(table: pa.Table, method: str, values) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Episode positions, mean and 95 % CI (lo, hi) over seeds of ``values(rows)`` per position, and the seeds.

    Block rows are placed at the block's mid-point; evaluation rows (with ``after_episodes``) at the
    training episodes played before them.
    """
    t = table.filter(pc.equal(table["method"], method))
    seeds = np.asarray(t["seed"])
    evals = "after_episodes" in t.column_names
    key = np.asarray(t["after_episodes" if evals else "block"])
    v = values(t)
    order = np.unique(key)
    grid = np.array([[v[(seeds == s) & (key == b)][0] for b in order] for s in np.unique(seeds)])
    if evals:
        return (order.astype(np.float64), *mean_ci95_columns(grid), len(grid))
    start = np.array([np.asarray(t["episode_start"])[key == b][0] for b in order])
    length = np.array([np.asarray(t["episodes"])[key == b][0] for b in order])
    return (start + length / 2.0, *mean_ci95_columns(grid), len(grid))


def interval_note(seeds: list[int]) -> str:
    """What the bands of curves of these seed counts are: "95 % CI" when every curve has two seeds or more,
    "one seed, no interval" when none has, "95 % CI with 2+ seeds" for a mix."""
    if min(seeds) >= 2:
        return "95 % CI"
    return "one seed, no interval" if max(seeds) < 2 else "95 % CI with 2+ seeds"


def _colors(names: list[str]) -> dict[str, tuple]:
    """A colour per curve: a method's own (:data:`COLORS`) when its name is the method's; the curves of one
    method in several dirs (``method [reading]``) get the colours no plain method of the figure uses."""
    palette = plt.get_cmap("tab20").colors
    used = {COLORS[n] for n in names if n in COLORS}
    free = iter([c for c in palette if c not in used] * (1 + len(names) // len(palette)))
    return {n: COLORS[n] if n in COLORS else next(free) for n in names}


def _plot(table: pa.Table, path: Path, values, ylabel: str, title: str, log: bool = False,
          switch_episode: int | str | None = None, marker: str | None = None,
          switches: dict[str, list[int]] | None = None) -> dict:
    """One curve per method, a band where it has two seeds or more; ``ylabel`` gets ``(<what>, <interval_note>)``
    with ``{}`` standing for it. ``log``: a symmetric-log axis (linear near 0), on which a method that sends
    nothing stays visible as a line at 0, with "(none)" in the legend. ``switches``: curve -> each agent's own
    switch episode (``--switch-episode auto``), drawn as ticks along the bottom in the curve's colour. Returns the
    legend's labels, the y-axis label, scale and limits, and the number of bands (what a reader of the picture
    sees)."""
    with _DRAWING:  # matplotlib is not thread-safe; kth grid finishes sweeps in threads
        fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
        curves = {m: _curves(table, m, values) for m in dict.fromkeys(table.column("method").to_pylist())}
        positive = [c[1][c[1] > 0].min() for c in curves.values() if (c[1] > 0).any()]
        colors = _colors(list(curves))
        bands = 0
        for method, (x, mean, lo, hi, seeds) in curves.items():
            color = colors[method]
            label = f"{method} (none)" if log and not mean.any() else method
            ax.plot(x, mean, label=label, lw=1.4, color=color, marker=marker, ms=3)
            if seeds >= 2:
                ax.fill_between(x, np.maximum(lo, 0.0) if log else lo, hi, color=color, alpha=0.2, lw=0)
                bands += 1
        switching = [m for m in curves if m.split(" [")[0] in SWITCHING]
        if isinstance(switch_episode, int) and switching:  # not "auto": each agent's E is its own
            ax.axvline(switch_episode, color=COLORS[switching[0].split(" [")[0]], ls="--", lw=1,
                       label=f"E = {switch_episode}")
        for method, episodes in (switches or {}).items():
            if method in curves and episodes:
                ax.plot(episodes, np.zeros(len(episodes)), ls="none", marker="|", ms=12, alpha=0.6,
                        color=colors[method], clip_on=False,
                        label=f"{method}: switch of each agent (median {int(np.median(episodes)):,})")
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel.format(interval_note([c[4] for c in curves.values()])))
        if log:
            ax.set_yscale("symlog", linthresh=min(positive, default=1.0), linscale=0.5)
            ax.set_ylim(bottom=0.0)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(frameon=False, fontsize=8)
        fig.tight_layout()
        fig.savefig(path)
        shown = {"labels": [t.get_text() for t in ax.get_legend().get_texts()], "ylabel": ax.get_ylabel(),
                 "yscale": ax.get_yscale(), "ylim": ax.get_ylim(), "bands": bands}
        plt.close(fig)
        return shown


def plot_sweep(table: pa.Table, out: Path, title: str, switch_episode: int | str | None = None,
               evals: pa.Table | None = None, switches: dict[str, list[int]] | None = None) -> dict[str, dict]:
    """Write ``success.png`` and ``messages.png`` into ``out`` (and ``eval.png`` from ``evals``, the greedy
    evaluation rows); ``switch_episode`` is KT-Hybrid's E, ``switches`` each agent's own under ``auto``
    (:func:`_plot`). File name -> what :func:`_plot` returns."""
    out = Path(out)
    shown = {}
    if evals is not None and evals.num_rows:
        m = int(np.asarray(evals["episodes"])[0])
        shown["eval.png"] = _plot(evals, out / "eval.png", lambda t: np.asarray(t["eval_success"]),
                                  f"greedy success rate ({m} episodes, {{}})", f"Greedy evaluation, {title}",
                                  switch_episode=switch_episode, marker="o", switches=switches)
    shown["success.png"] = _plot(table, out / "success.png", lambda t: np.asarray(t["success"]),
                                 "success rate (per block, {})", f"Success rate, {title}",
                                 switch_episode=switch_episode, switches=switches)

    def per_episode(t: pa.Table) -> np.ndarray:
        total = sum(np.asarray(t[k], dtype=np.float64) for k in TRANSFER_KINDS)
        return total / np.asarray(t["episodes"])

    shown["messages.png"] = _plot(table, out / "messages.png", per_episode, "transfer messages per episode ({})",
                                  f"Transfer messages (all kinds), {title}", log=True, switch_episode=switch_episode,
                                  switches=switches)
    return shown
