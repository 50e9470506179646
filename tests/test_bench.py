"""The benchmarks measure what they say: the same work for any number of workers, real spinning agents."""

from __future__ import annotations

import pytest

from launch.bench.lockstep_floor import lockstep_floor
from launch.bench.sweep_throughput import engine_rate


def test_engine_rate_counts_the_same_agent_steps_for_one_and_two_workers():
    one = engine_rate("3a5m", "idqn", seeds=2, episodes=3, warmup=1, workers=1)
    two = engine_rate("3a5m", "idqn", seeds=2, episodes=3, warmup=1, workers=2)
    assert one["agent_steps"] == two["agent_steps"] > 0  # the same episodes, so the same agent-steps
    assert two["cpu_s"] > 0 and 0.0 <= two["host_steal_share"] <= 1.0


@pytest.mark.slow
def test_lockstep_floor_runs_every_step_and_counts_the_agents_cpu():
    r = lockstep_floor(2, work_us=300.0, steps=200, warmup=10)
    assert r["steps"] == 200 and r["steps_per_s"] > 0
    # Each of the 2 agents spins 300 us of CPU per step: their CPU alone is at least 0.6 ms per step.
    assert r["cpu_ms_per_step"] >= 0.6
