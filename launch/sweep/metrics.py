"""Per-block metrics: one row per (method, seed, block of episodes), in a columnar file.

Both runtimes write the same columns: ``kth sweep`` and ``kth run``. During a run the
rows go to an Arrow IPC stream per method (appended block by block, readable up to the
last finished block after a crash); the finished result is ``metrics.parquet``.

Greedy evaluation (``--eval-every K --eval-episodes M``) has a table of its own, ``eval.parquet``
(:data:`EVAL_SCHEMA`): one row per (method, seed, evaluation point), ``after_episodes`` = the
training episodes played before it (K, 2K, ...), ``episodes`` = M, and the rates of its M x n
agent-episodes. A table of its own, because the points need not fall on block ends (K and the
block are independent) and the block rows stay as they were. ``block`` is the block of the last
training episode before the point (what a resumed sweep keeps).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.ipc
import pyarrow.parquet as pq

from agent_node.accounting import TRANSFER_KINDS
from env_server.mnt_core import Outcome
from launch.sweep import stats

OUTCOME_COLUMNS = ("success", "mine", "collision", "timeout")
_OUTCOME_OF = dict(zip(OUTCOME_COLUMNS, (Outcome.TARGET, Outcome.MINE, Outcome.COLLISION, Outcome.TIMEOUT)))

SCHEMA = pa.schema(
    [("method", pa.string()), ("seed", pa.int64()), ("block", pa.int64()), ("episode_start", pa.int64()),
     ("episodes", pa.int64())]
    + [(c, pa.float64()) for c in OUTCOME_COLUMNS]
    + [(k, pa.int64()) for k in TRANSFER_KINDS]
    + [("deliveries", pa.int64()), ("agent_steps", pa.int64())]
)

EVAL_COLUMNS = tuple(f"eval_{c}" for c in OUTCOME_COLUMNS)
EVAL_SCHEMA = pa.schema(
    [("method", pa.string()), ("seed", pa.int64()), ("block", pa.int64()), ("after_episodes", pa.int64()),
     ("episodes", pa.int64())] + [(c, pa.float64()) for c in EVAL_COLUMNS]
)


def _rates(outcomes: np.ndarray) -> dict[str, np.ndarray]:
    """Per row of ``outcomes`` (S, k, n): the fraction of its agent-episodes with each outcome."""
    return {name: (outcomes == code).mean(axis=(1, 2)) for name, code in _OUTCOME_OF.items()}


def eval_table(method: str, seeds: np.ndarray, block: int, after_episodes: int, outcomes: np.ndarray) -> pa.Table:
    """Rows of one evaluation point for every seed; ``outcomes`` (S, M, n) of the M greedy episodes."""
    s = outcomes.shape[0]
    cols = {"method": [method] * s, "seed": np.asarray(seeds, np.int64), "block": np.full(s, block),
            "after_episodes": np.full(s, after_episodes), "episodes": np.full(s, outcomes.shape[1])}
    cols |= {f"eval_{k}": v for k, v in _rates(outcomes).items()}
    return pa.table(cols, schema=EVAL_SCHEMA)


def block_table(method: str, seeds: np.ndarray, block: int, episode_start: int, outcomes: np.ndarray,
                messages: np.ndarray, deliveries: np.ndarray, agent_steps: np.ndarray) -> pa.Table:
    """Rows of one block for every seed.

    ``outcomes`` (S, k, n) Outcome codes of k episodes; ``messages`` (S, k, 3) by TRANSFER_KINDS;
    ``deliveries`` and ``agent_steps`` (S, k). Rates are fractions of the block's agent-episodes.
    """
    s, k, _ = outcomes.shape
    cols = {
        "method": [method] * s, "seed": np.asarray(seeds, np.int64), "block": np.full(s, block),
        "episode_start": np.full(s, episode_start), "episodes": np.full(s, k),
    }
    cols |= _rates(outcomes)
    for i, kind in enumerate(TRANSFER_KINDS):
        cols[kind] = messages[:, :, i].sum(1)
    cols["deliveries"] = deliveries.sum(1)
    cols["agent_steps"] = agent_steps.sum(1)
    return pa.table(cols, schema=SCHEMA)


class BlockStream:
    """Appends block tables to an Arrow IPC stream file, flushed after every block."""

    def __init__(self, path: Path, keep_blocks: int | None = None, schema: pa.Schema = SCHEMA) -> None:
        """Open ``path``; with ``keep_blocks``, keep the rows of blocks < keep_blocks already there."""
        self.path = Path(path)
        kept = read_stream(self.path, schema) if keep_blocks is not None and self.path.exists() else None
        self._sink = pa.OSFile(str(self.path), "wb")
        self._writer = pa.ipc.new_stream(self._sink, schema)
        if kept is not None and kept.num_rows:
            mask = np.asarray(kept.column("block")) < keep_blocks
            self.write(kept.filter(pa.array(mask)))

    def write(self, table: pa.Table) -> None:
        """Append ``table`` and flush it to the file."""
        self._writer.write_table(table)
        self._sink.flush()

    def close(self) -> None:
        """Finish the stream."""
        self._writer.close()
        self._sink.close()


def read_stream(path: Path, schema: pa.Schema = SCHEMA) -> pa.Table:
    """Every complete record batch of a block stream; a cut-off tail is ignored (no file: no rows)."""
    batches = []
    try:
        with pa.ipc.open_stream(pa.OSFile(str(path), "rb")) as reader:
            for batch in reader:
                batches.append(batch)
    except (pa.ArrowInvalid, OSError):
        pass  # a stream cut by a crash ends at its last complete batch
    return pa.Table.from_batches(batches, schema=schema)


def write_parquet(tables: list[pa.Table], path: Path, schema: pa.Schema = SCHEMA) -> pa.Table:
    """Concatenate tables into one Parquet file; returns the table."""
    table = pa.concat_tables(tables) if tables else schema.empty_table()
    pq.write_table(table, str(path))
    return table


def per_episode_by_seed(t: pa.Table, columns: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per seed of the rows ``t``: the sum of ``columns`` over its rows divided by its episodes.

    Returns (seeds in ascending order, values).
    """
    seed = np.asarray(t["seed"])
    episodes = np.asarray(t["episodes"], dtype=np.float64)
    total = sum(np.asarray(t[c], dtype=np.float64) for c in columns)
    seeds = np.unique(seed)
    return seeds, np.array([total[seed == s].sum() / episodes[seed == s].sum() for s in seeds])


def summarize(table: pa.Table, n_episodes: int, final_fraction: float = 0.1, evals: pa.Table | None = None) -> dict:
    """Per-method summary over seeds (see docs/usage.md, "kth sweep").

    ``success_mean``/``success_std``: mean and sample std over seeds of each seed's success rate over
    the whole training; ``final_success_mean``: the same over the last ``final_fraction`` of the episodes.
    Transfer messages and deliveries are per episode (all agents of a field together), averaged over seeds.
    ``success_ci95``, ``success_iqm``, ``success_iqm_ci95`` and the same of ``final_success`` are
    :func:`launch.sweep.stats.describe`'s; ``per_seed`` holds the per-seed values they come from.
    With ``evals`` (:data:`EVAL_SCHEMA` rows), a method evaluated greedily also gets :func:`eval_summary`'s keys.
    """
    out: dict[str, dict] = {}
    methods = list(dict.fromkeys(table.column("method").to_pylist()))
    final_start = n_episodes - max(1, int(round(n_episodes * final_fraction)))
    for method in methods:
        t = table.filter(pc.equal(table["method"], method))
        seed = np.asarray(t["seed"])
        episodes = np.asarray(t["episodes"], dtype=np.float64)
        start = np.asarray(t["episode_start"])
        seeds = np.unique(seed)

        def per_seed(col: str, rows: np.ndarray | None = None) -> np.ndarray:
            v = np.asarray(t[col], dtype=np.float64)
            sel = np.ones(len(v), bool) if rows is None else rows
            return np.array([np.average(v[(seed == s) & sel], weights=episodes[(seed == s) & sel])
                             for s in seeds])

        def sum_per_episode(col: str) -> float:
            return float(per_episode_by_seed(t, [col])[1].mean())

        success = per_seed("success")
        final = start >= final_start
        if not final.any():
            final = start == start.max()
        final_success = per_seed("success", final)
        entry = {
            "seeds": len(seeds),
            "episodes": int(episodes[seed == seeds[0]].sum()),
            "success_mean": float(success.mean()),
            "success_std": float(success.std(ddof=1)) if len(seeds) > 1 else 0.0,
            "final_success_mean": float(final_success.mean()),
        }
        for col in ("mine", "collision", "timeout"):
            entry[f"{col}_mean"] = float(per_seed(col).mean())
        entry["transfer_messages_per_episode"] = {k: sum_per_episode(k) for k in TRANSFER_KINDS}
        entry["deliveries_per_episode"] = sum_per_episode("deliveries")
        entry["agent_steps"] = int(np.asarray(t["agent_steps"]).sum())
        entry |= stats.describe(success, "success") | stats.describe(final_success, "final_success")
        entry["per_seed"] = {"seed": seeds.tolist(), "success": success.tolist(), "final_success": final_success.tolist()}
        ev = None if evals is None else evals.filter(pc.equal(evals["method"], method))
        if ev is not None and ev.num_rows:
            greedy, final_eval, auc = eval_summary(ev, seeds)
            entry |= greedy
            entry["per_seed"]["eval_success_final"] = final_eval.tolist()
            entry["per_seed"]["eval_success_auc"] = auc.tolist()
        out[method] = entry
    return out


def eval_summary(t: pa.Table, seeds: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
    """One method's greedy evaluation: ``eval_success_final`` (mean over seeds of the last point's success
    rate) and ``eval_success_auc`` (the area under each seed's evaluation curve over its points, as a mean
    success rate: the points are evenly spaced) with :func:`launch.sweep.stats.describe`'s keys,
    ``eval_episodes`` (M) and ``eval_episodes_final``, and ``eval_curve``: per point ``after_episodes``, the
    ``mean`` over seeds and its 95 % t interval ``ci95`` ([lo, hi] per point; null with one seed); and the
    per-seed success rates of the last point and the per-seed areas."""
    seed, after = np.asarray(t["seed"]), np.asarray(t["after_episodes"])
    v = np.asarray(t["eval_success"], dtype=np.float64)
    points = np.unique(after)
    grid = np.array([[v[(seed == s) & (after == p)][0] for p in points] for s in seeds])
    final, auc = grid[:, -1], grid.mean(axis=1)
    mean, lo, hi = stats.mean_ci95_columns(grid)
    ci = [[float(a), float(b)] for a, b in zip(lo, hi)] if len(seeds) > 1 else None
    sizes = np.asarray(t["episodes"])
    return {"eval_success_final": float(final.mean()), **stats.describe(final, "eval_success_final"),
            "eval_success_auc": float(auc.mean()), **stats.describe(auc, "eval_success_auc"),
            "eval_episodes": int(sizes[0]),
            "eval_episodes_final": int(sizes[after == points[-1]][0]),
            "eval_curve": {"after_episodes": points.tolist(), "mean": mean.tolist(), "ci95": ci}}, final, auc
