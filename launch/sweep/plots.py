"""Figures in the manner of the paper's Figures 4 and 5: mean and one-std band over seeds."""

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

#: One colour per method, the same in every figure.
COLORS = dict(zip(METHOD_NAMES, plt.get_cmap("tab10").colors))


def _curves(table: pa.Table, method: str, values) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episode mid-points of the blocks, and mean and std over seeds of ``values(rows)`` per block."""
    t = table.filter(pc.equal(table["method"], method))
    seeds = np.asarray(t["seed"])
    blocks = np.asarray(t["block"])
    v = values(t)
    order = np.unique(blocks)
    grid = np.array([[v[(seeds == s) & (blocks == b)][0] for b in order] for s in np.unique(seeds)])
    start = np.array([np.asarray(t["episode_start"])[blocks == b][0] for b in order])
    length = np.array([np.asarray(t["episodes"])[blocks == b][0] for b in order])
    return start + length / 2.0, grid.mean(0), grid.std(0)


def _plot(table: pa.Table, path: Path, values, ylabel: str, title: str, log: bool = False) -> dict:
    """One curve per method; ``log``: a symmetric-log axis (linear near 0), on which a method that sends
    nothing stays visible as a line at 0, with "(none)" in the legend. Returns the legend's labels, the
    y-axis scale and limits (what a reader of the picture sees)."""
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    curves = {m: _curves(table, m, values) for m in dict.fromkeys(table.column("method").to_pylist())}
    positive = [c[1][c[1] > 0].min() for c in curves.values() if (c[1] > 0).any()]
    for method, (x, mean, std) in curves.items():
        color = COLORS.get(method)
        label = f"{method} (none)" if log and not mean.any() else method
        ax.plot(x, mean, label=label, lw=1.4, color=color)
        ax.fill_between(x, np.maximum(mean - std, 0.0 if log else -np.inf), mean + std, color=color, alpha=0.2, lw=0)
    ax.set_xlabel("episode")
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("symlog", linthresh=min(positive, default=1.0), linscale=0.5)
        ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    shown = {"labels": [t.get_text() for t in ax.get_legend().get_texts()], "yscale": ax.get_yscale(),
             "ylim": ax.get_ylim()}
    plt.close(fig)
    return shown


def plot_sweep(table: pa.Table, out: Path, title: str) -> dict[str, dict]:
    """Write ``success.png`` and ``messages.png`` into ``out``; file name -> what :func:`_plot` returns."""
    out = Path(out)
    success = _plot(table, out / "success.png", lambda t: np.asarray(t["success"]), "success rate (per block)",
                    f"Success rate, {title}")

    def per_episode(t: pa.Table) -> np.ndarray:
        total = sum(np.asarray(t[k], dtype=np.float64) for k in TRANSFER_KINDS)
        return total / np.asarray(t["episodes"])

    return {"success.png": success,
            "messages.png": _plot(table, out / "messages.png", per_episode, "transfer messages per episode",
                                  f"Transfer messages (all kinds), {title}", log=True)}
