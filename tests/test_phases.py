"""Transfer messages per episode by phase (launch/sweep/phases.py), on rows worked out by hand."""

from __future__ import annotations

import pyarrow as pa
import pytest

from launch.sweep import metrics, phases, stats


def _rows(rows: list[tuple]) -> pa.Table:
    """(method, seed, block, episode_start, episodes, experience, advice_query, advice_reply) per row."""
    cols = {name: [] for name in metrics.SCHEMA.names}
    for method, seed, block, start, episodes, exp, query, reply in rows:
        for name, v in zip(("method", "seed", "block", "episode_start", "episodes", "experience", "advice_query",
                            "advice_reply"), (method, seed, block, start, episodes, exp, query, reply)):
            cols[name].append(v)
        for name in ("success", "mine", "collision", "timeout"):
            cols[name].append(0.0)
        cols["deliveries"].append(0)
        cols["agent_steps"].append(0)
    return pa.table(cols, schema=metrics.SCHEMA)


def test_windows_of_a_run():
    assert phases.windows(5000, 500) == {"first 10%": (0, 500), "last 10%": (4500, 5000),
                                         "before E": (0, 500), "from E": (500, 5000), "all": (0, 5000)}
    assert phases.windows(30, None) == {"first 10%": (0, 3), "last 10%": (27, 30), "all": (0, 30)}


def test_messages_per_episode_by_hand():
    t = _rows([("kt", 0, 0, 0, 10, 100, 0, 0), ("kt", 0, 1, 10, 10, 0, 30, 10), ("kt", 0, 2, 20, 5, 0, 5, 0),
               ("kt", 1, 0, 0, 10, 50, 0, 0), ("kt", 1, 1, 10, 10, 0, 10, 10), ("kt", 1, 2, 20, 5, 0, 15, 5),
               ("etl", 0, 1, 10, 10, 999, 999, 999)])
    before = phases.messages_per_episode(t, "kt", 0, 10)
    assert before["per_seed"] == [10.0, 5.0] and before["mean"] == 7.5
    assert before["ci95"] == pytest.approx(stats.mean_ci95([10.0, 5.0]))
    # from episode 10: seed 0 (30 + 10 + 5) / 15 = 3, seed 1 (10 + 10 + 15 + 5) / 15 = 8/3
    after = phases.messages_per_episode(t, "kt", 10, 25)
    assert after["per_seed"] == pytest.approx([3.0, 8 / 3]) and after["seeds"] == [0, 1]
    with pytest.raises(ValueError, match="no block starts in episodes 25-29"):
        phases.messages_per_episode(t, "kt", 25, 30)
