"""Transfer messages per episode over windows of training: the first and last 10 %, and before and after E.

The paper's claims about communication are about phases: MeTL-ES's experience messages fall fast as
its agents learn, and KT-Hybrid sends fewer messages than eTL in its Boosting phase (from the switch
episode E on). Per method of a sweep's ``metrics.parquet`` rows, each window's messages per episode
(all agents of a field together, every transfer kind summed) are a per-seed value; the window's figure
is their mean with a 95 % t interval over seeds (:func:`launch.sweep.stats.mean_ci95`). A window is
a range of block starts, so it holds whole blocks.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

from agent_node.accounting import TRANSFER_KINDS
from launch.sweep import metrics, stats


def windows(episodes: int, switch_episode: int | str | None, fraction: float = 0.1) -> dict[str, tuple[int, int]]:
    """name -> [first, stop) episode range of block starts: ``first 10 %``, ``last 10 %``, with a
    switch episode E ``before E`` and ``from E`` (not with ``auto``: each agent's E is its own), and
    ``all`` (the whole run: what a run costs)."""
    edge = max(1, int(round(episodes * fraction)))
    out = {f"first {fraction:.0%}": (0, edge), f"last {fraction:.0%}": (episodes - edge, episodes)}
    if isinstance(switch_episode, int):
        out |= {"before E": (0, switch_episode), "from E": (switch_episode, episodes)}
    return out | {"all": (0, episodes)}


def messages_per_episode(table: pa.Table, method: str, first: int, stop: int) -> dict:
    """Per seed, transfer messages per episode over blocks starting in [first, stop) of ``method``;
    ``{"seeds", "per_seed", "mean", "ci95"}``. ValueError when no block starts there."""
    t = table.filter(pc.and_(pc.equal(table["method"], method),
                             pc.and_(pc.greater_equal(table["episode_start"], first),
                                     pc.less(table["episode_start"], stop))))
    if t.num_rows == 0:
        raise ValueError(f"{method}: no block starts in episodes {first}-{stop - 1}")
    seeds, per_seed = metrics.per_episode_by_seed(t, TRANSFER_KINDS)
    return {"seeds": seeds.tolist(), "per_seed": per_seed.tolist(), "mean": float(per_seed.mean()),
            "ci95": stats.mean_ci95(per_seed)}
