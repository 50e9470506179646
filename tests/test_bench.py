"""The benchmarks measure what they say: the same work for any number of workers, real spinning agents."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_node import kernel
from agent_node.qnet import init_qnet
from launch.bench.lockstep_floor import lockstep_floor
from protocol.counters import cpu_s_of
from launch.bench.host_cores import UNIT_ITERATIONS, Spinners, spin
from launch.bench.sweep_throughput import (SPIN_UNITS_PER_EPISODE, PlainLoop, cell_estimate, engine_rate, fastest_of,
                                           peak_rss, turns_rate)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_engine_rate_counts_the_same_agent_steps_for_one_and_two_workers():
    one = engine_rate("3a5m", "idqn", seeds=2, episodes=3, warmup=1, workers=1)
    two = engine_rate("3a5m", "idqn", seeds=2, episodes=3, warmup=1, workers=2)
    assert one["agent_steps"] == two["agent_steps"] > 0  # the same episodes, so the same agent-steps
    assert two["cpu_s"] > 0 and 0.0 <= two["host_steal_share"] <= 1.0


def test_compiled_share_is_a_share_of_the_engines_cpu():
    from agent_node import kernel

    r = engine_rate("3a5m", "idqn", seeds=6, episodes=4, warmup=1, workers=1)
    if kernel.KERNEL is None:
        assert r["compiled_share"] is None
    else:
        assert 0.0 < r["compiled_share"] <= 1.0  # the kernel's calls are part of this process's CPU
        before = kernel.KERNEL.cpu_ns()
        engine_rate("3a5m", "idqn", seeds=2, episodes=1, warmup=1, workers=1)
        assert kernel.KERNEL.cpu_ns() > before  # counted while measuring ...
        after = kernel.KERNEL.cpu_ns()
        q = np.empty((1, 5), np.float32)
        net = init_qnet(np.zeros(1, np.int64), np.zeros(1, np.int64), 28, 36)
        kernel.KERNEL.forward(net.arrays(), np.zeros(1, np.int64), np.zeros((1, 28), np.float32), q)
        assert kernel.KERNEL.cpu_ns() == after  # ... and not after


def test_the_plain_loop_plays_the_same_episodes_every_run_and_leaves_torchs_generator_alone():
    """Seeded networks, resets and exploration: two loops count the same agent-steps episode by episode (its
    unseeded networks did not), and the global torch generator is where it was (the seeds are set on a fork)."""
    import torch

    torch.manual_seed(12345)
    state = torch.get_rng_state()
    a = PlainLoop("3a5m", seeds=2)
    first = [a.episode(e) for e in range(3)]
    assert torch.equal(torch.get_rng_state(), state)
    torch.manual_seed(999)  # another global state: the loop's own seeds decide
    b = PlainLoop("3a5m", seeds=2)
    assert [b.episode(e) for e in range(3)] == first and min(first) > 0


def test_engines_in_turns_play_their_own_episodes_and_sum_each_sides_cpu():
    """Taken in turns with another engine and the plain loop, an engine plays the episodes it plays alone (the same
    agent-steps); the fastest of the runs has the least CPU time, every side's together."""
    cases = {"one": {"method": "idqn", "workers": 1}, "two": {"method": "idqn", "workers": 2},
             "metl-es": {"method": "metl-es", "workers": 1}}  # one episode per turn, a two-worker engine too
    r = fastest_of(2, turns_rate, "3a5m", cases, seeds=2, plain_seeds=1, episodes=2, warmup=1)
    alone = engine_rate("3a5m", "idqn", seeds=2, episodes=2, warmup=1)
    eng, plain = r["engines"], r["plain_loop"]
    assert eng["one"]["agent_steps"] == eng["two"]["agent_steps"] == alone["agent_steps"] > 0
    assert plain["agent_steps"] > 0 and eng["metl-es"]["method"] == "metl-es" and eng["two"]["workers"] == 2
    assert len(r["runs"]) == 2 and r["cpu_s"] == min(run["cpu_s"] for run in r["runs"])
    assert r["cpu_s"] == pytest.approx(sum(e["cpu_s"] for e in eng.values()) + plain["cpu_s"])
    assert r["agent_steps"] == sum(e["agent_steps"] for e in eng.values()) + plain["agent_steps"]
    assert eng["two"]["compiled_share"] is None  # its kernel runs in the workers
    assert 0.0 <= plain["host_idle_share"] <= 1.0 and 0.0 <= plain["host_steal_share"] <= 1.0


def test_fastest_of_refuses_runs_of_different_work():
    """Measurements that count different agent-steps are not one measurement repeated: refused."""
    import random

    with pytest.raises(RuntimeError, match="different agent-steps"):
        fastest_of(3, lambda: {"agent_steps": random.getrandbits(60), "cpu_s": 1.0, "wall_s": 1.0})


def test_bench_sweep_prints_and_writes_each_side_and_their_ratio(tmp_path, capsys):
    """``kth bench sweep``: the engine's and the plain loop's lines (the loop's agent-steps and CPU-seconds, the
    host's steal and idle), the ratio of their runs in turns, and a JSON whose ratio per CPU-second is the two
    sides' rates divided."""
    import json

    from launch.cli import main as kth

    out = tmp_path / "bench.json"
    assert kth(["bench", "sweep", "--seeds", "2", "--episodes", "2", "--workers", "1", "--plain-seeds", "1",
                "--repeats", "2", "--no-memory", "--no-15a3m", "--no-methods", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.read_text())
    plain, engine = r["plain_loop"], r["engine"]
    assert f"over {plain['agent_steps']} agent-steps, {plain['cpu_s']:.1f} CPU-s; host steal" in printed
    assert printed.count("idle") == 2  # the engine's line and the plain loop's
    assert r["ratio_per_cpu_s"] == engine["agent_steps_per_cpu_s"] / plain["agent_steps_per_cpu_s"]
    assert engine["workers"] == 1 and len(r["runs"]) == 2
    one = [run["engines"]["idqn"]["agent_steps_per_cpu_s"] / run["plain_loop"]["agent_steps_per_cpu_s"]
           for run in r["runs"]]
    assert r["ratio_one_worker_per_cpu_s"] in one
    assert f"per CPU-second: {r['ratio_one_worker_per_cpu_s']:.1f}x (each run: {one[0]:.1f}x, {one[1]:.1f}x)" in printed


@pytest.mark.skipif(len(kernel.builds()) < 2, reason="one kernel build on this CPU (or none)")
def test_bench_sweep_builds_runs_each_other_build_in_the_same_turns_on_the_same_episodes(tmp_path, capsys):
    """``--builds``: the one-worker engine on every other build this CPU runs plays the chosen build's episodes (the
    same agent-steps: the same bits), and its rate is printed as a share of the chosen build's."""
    import json

    from launch.cli import main as kth

    out = tmp_path / "bench.json"
    assert kth(["bench", "sweep", "--seeds", "2", "--episodes", "2", "--workers", "1", "--plain-seeds", "1",
                "--repeats", "1", "--no-memory", "--no-15a3m", "--no-methods", "--builds", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert list(r["engine_by_build"]) == [b for b in kernel.builds() if b != kernel.CHOSEN_BUILD]
    for name, e in r["engine_by_build"].items():
        assert e["agent_steps"] == r["engine"]["agent_steps"] > 0
        share = e["agent_steps_per_cpu_s"] / r["engine"]["agent_steps_per_cpu_s"]
        assert f"idqn on {name:<8} 1 worker: {e['agent_steps_per_cpu_s']:7.0f}" in printed
        assert f"{share:.2f} of the chosen build's" in printed


def test_bench_sweep_measures_two_workers_in_turns_with_one_and_prints_their_speedup(tmp_path, capsys):
    """The speed-up of --workers 2 comes from the two engines measured in turns over the same episodes: the same
    agent-steps on both sides, and the printed ratio is their wall-clock rates divided."""
    import json

    from launch.cli import main as kth

    out = tmp_path / "bench.json"
    assert kth(["bench", "sweep", "--seeds", "2", "--episodes", "2", "--workers", "2", "--plain-seeds", "1",
                "--repeats", "1", "--no-memory", "--no-15a3m", "--no-methods", "--workers-episodes", "3",
                "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.read_text())
    one, many = r["engine_by_workers"]
    assert (one["workers"], many["workers"]) == (1, 2) and one["agent_steps"] == many["agent_steps"]
    assert r["workers_speedup"] == many["agent_steps_per_s"] / one["agent_steps_per_s"]
    # beside them, in the same turns (3 episodes: fewer than a sweep's block), the host's own scaling over its cores
    spin = r["host_cores"]
    assert spin["host one"]["units"] == 3 * SPIN_UNITS_PER_EPISODE and spin["host many"]["units"] == 2 * 3 * SPIN_UNITS_PER_EPISODE
    assert spin["host one"]["cpu_s"] > 0 and spin["host many"]["cpu_s"] > spin["host one"]["cpu_s"] / 2
    assert r["host_cores_scaling"] == spin["host many"]["units_per_s"] / spin["host one"]["units_per_s"]
    assert (f"2 workers / 1 worker, wall-clock: {r['workers_speedup']:.2f}x (the two in turns of 3 episodes); the "
            f"host: a CPU-bound loop in 2 processes / in 1, the same turns: {r['host_cores_scaling']:.2f}x") in printed
    assert f"the engine's / the loop's: {r['workers_speedup'] / r['host_cores_scaling']:.2f}" in printed


def test_spinners_do_the_same_units_in_every_process():
    """Each of n processes spins the units asked for (the loop's result checked by hand), and their CPU shows it."""
    n = UNIT_ITERATIONS
    assert spin(1) == (n - 1) * n * (2 * n - 1) // 6  # sum of i * i for i < n
    spinners = Spinners(2)
    pids = spinners.pids()
    try:
        before = cpu_s_of(pids)
        assert spinners.run(5) == 10
        assert cpu_s_of(pids) - before > 0
    finally:
        spinners.close()
    assert not any(Path(f"/proc/{pid}").exists() for pid in pids)  # ended and reaped


def test_the_hosts_steal_and_idle_shares_are_of_every_tick_between_two_counts():
    """Hand-computed: 100 ticks between the counts, 30 idle and 10 iowait (40 %), 5 steal (5 %)."""
    from protocol.counters import idle_share, steal_share

    before = dict.fromkeys(("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal"), 7)
    after = before | {"user": 7 + 50, "system": 7 + 5, "idle": 7 + 30, "iowait": 7 + 10, "steal": 7 + 5}
    assert idle_share(before, after) == pytest.approx(0.40) and steal_share(before, after) == pytest.approx(0.05)
    assert idle_share(before, before) == 0.0


def test_cell_estimate_adds_each_methods_cpu_time():
    """Hand-computed: 2 seeds x 10 episodes of 30 agent-steps = 600 per method; idqn at 300 per CPU-s is 2 s,
    metl-es at 100 is 6 s, kt-hybrid 10 % at metl-es's rate (0.6 s) and 90 % at 200 (2.7 s)."""
    rates = {"idqn": {"agent_steps_per_cpu_s": 300.0, "agent_steps_per_seed_episode": 50.0},
             "metl-es": {"agent_steps_per_cpu_s": 100.0, "agent_steps_per_seed_episode": 50.0},
             "kt-hybrid": {"agent_steps_per_cpu_s": 200.0, "agent_steps_per_seed_episode": 50.0}}
    e = cell_estimate(rates, seeds=2, episodes=10, speedup=2.0, steps_per_seed_episode=30.0)
    assert e["agent_steps"] == 1800 and e["cpu_s"] == pytest.approx(2.0 + 6.0 + 0.6 + 2.7)
    assert e["wall_s_workers"] == pytest.approx(e["cpu_s"] / 2.0)
    measured = cell_estimate({"idqn": rates["idqn"]}, seeds=2, episodes=10, speedup=1.0)
    assert measured["agent_steps"] == 1000 and measured["cpu_s"] == pytest.approx(1000 / 300)


@pytest.mark.slow
def test_lockstep_floor_runs_every_step_and_counts_the_agents_cpu():
    r = lockstep_floor(2, work_us=300.0, steps=200, warmup=10)
    assert r["steps"] == 200 and r["steps_per_s"] > 0
    # Each of the 2 agents spins 300 us of CPU per step: their CPU alone is at least 0.6 ms per step.
    assert r["cpu_ms_per_step"] >= 0.6


@pytest.mark.slow
def test_lockstep_floor_with_messages_exchanges_valid_observations_and_actions():
    """The router decodes every reply as an Action (MessageError otherwise): the agents decoded a real
    Observation and answered with a real Action, not the fixed filler of the plain floor."""
    r = lockstep_floor(2, steps=100, warmup=5, messages=True)
    assert r["messages"] is True and r["steps"] == 100 and r["steps_per_s"] > 0


def test_the_floors_observations_are_valid_wire_messages():
    from launch.bench.lockstep_floor import _context, _observation
    from protocol import messages as m

    for k in (0, 1, 31):
        obs = m.decode(m.encode(_observation(3, 2, k)), _context(3), m.Observation)
        assert (obs.episode, obs.step, obs.agent) == (k // 30, k % 30, 2)
        assert obs.mask.tolist() == [True, True, k % 2 == 0, True, True]


def test_a_child_reports_its_own_peak_rss_not_its_parents():
    """A node's ``peak_rss_kib`` (summary.json's ``peak_rss_mib``): ru_maxrss would carry this process's 300 MB
    over fork and exec into the child; VmHWM is the child's own (a bare python with numpy: well under 100 MB)."""
    ballast = bytearray(300 * 2**20)  # touched: 300 MB resident here
    code = "from protocol.counters import peak_rss_kib; print(peak_rss_kib())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert 1_000 < int(r.stdout) < 100 * 1024 < len(ballast) // 1024


def test_peak_rss_child_reports_at_least_its_full_replay_buffers():
    """The 15a3m memory figure of ``kth bench sweep``: a child fills every replay buffer and reports its VmHWM."""
    import numpy as np

    from agent_node.methods import make_method
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    buffers = SweepEngine(scenario_config("3a5m"), make_method("kt-hybrid", 10, 1), 10, np.arange(4)).learner.buffer.data.nbytes
    rss = peak_rss("3a5m", 4, episodes=1)
    assert buffers < rss < buffers + 2 * 2**30
