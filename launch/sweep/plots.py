"""Figures in the manner of the paper's Figures 4 and 5: the mean over seeds per block, with a band of
its 95 % confidence interval (t interval over seeds, :func:`launch.sweep.stats.mean_ci95_columns`),
and KT-Hybrid's switch episode E as a vertical line."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.compute as pc  # noqa: E402

from agent_node.accounting import TRANSFER_KINDS  # noqa: E402
from agent_node.methods import METHOD_NAMES  # noqa: E402
from launch.sweep.stats import mean_ci95_columns  # noqa: E402

#: One colour per method, the same in every figure.
COLORS = dict(zip(METHOD_NAMES, plt.get_cmap("tab10").colors))


def _curves(table: pa.Table, method: str, values) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Episode positions, and mean and 95 % CI (lo, hi) over seeds of ``values(rows)`` per position.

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
        return (order.astype(np.float64), *mean_ci95_columns(grid))
    start = np.array([np.asarray(t["episode_start"])[key == b][0] for b in order])
    length = np.array([np.asarray(t["episodes"])[key == b][0] for b in order])
    return (start + length / 2.0, *mean_ci95_columns(grid))


def _plot(table: pa.Table, path: Path, values, ylabel: str, title: str, log: bool = False,
          switch_episode: int | None = None, marker: str | None = None) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    curves = {m: _curves(table, m, values) for m in dict.fromkeys(table.column("method").to_pylist())}
    positive = [c[1][c[1] > 0].min() for c in curves.values() if (c[1] > 0).any()]
    floor = min(positive) / 3 if log and positive else -np.inf  # a log axis cannot show a band down to 0
    for method, (x, mean, lo, hi) in curves.items():
        color = COLORS.get(method)
        ax.plot(x, mean, label=method, lw=1.4, color=color, marker=marker, ms=3)
        ax.fill_between(x, np.maximum(lo, floor), hi, color=color, alpha=0.2, lw=0)
    if switch_episode is not None and "kt-hybrid" in curves:
        ax.axvline(switch_episode, color=COLORS["kt-hybrid"], ls="--", lw=1, label=f"E = {switch_episode}")
    ax.set_xlabel("episode")
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("log")
        ax.set_ylim(bottom=floor)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_sweep(table: pa.Table, out: Path, title: str, switch_episode: int | None = None,
               evals: pa.Table | None = None) -> None:
    """Write ``success.png`` and ``messages.png`` into ``out`` (and ``eval.png`` from ``evals``, the greedy
    evaluation rows); ``switch_episode`` is KT-Hybrid's E."""
    out = Path(out)
    if evals is not None and evals.num_rows:
        m = int(np.asarray(evals["episodes"])[0])
        _plot(evals, out / "eval.png", lambda t: np.asarray(t["eval_success"]),
              f"greedy success rate ({m} episodes, 95 % CI)", f"Greedy evaluation, {title}",
              switch_episode=switch_episode, marker="o")
    _plot(table, out / "success.png", lambda t: np.asarray(t["success"]), "success rate (per block, 95 % CI)",
          f"Success rate, {title}", switch_episode=switch_episode)

    def per_episode(t: pa.Table) -> np.ndarray:
        total = sum(np.asarray(t[k], dtype=np.float64) for k in TRANSFER_KINDS)
        return total / np.asarray(t["episodes"])

    talking = pc.greater(sum(np.asarray(table[k], dtype=np.int64) for k in TRANSFER_KINDS), 0)
    methods = set(table.filter(talking).column("method").to_pylist())
    if methods:  # methods that never send a message have no curve on a log axis
        talkers = table.filter(pc.is_in(table["method"], pa.array(sorted(methods))))
        _plot(talkers, out / "messages.png", per_episode, "transfer messages per episode",
              f"Transfer messages (all kinds), {title}", log=True, switch_episode=switch_episode)
