"""``kth bench grid``: a 2-sweep ``kth grid`` on a local two-node Ray cluster against one single-worker sweep.

One run measures, on the same machine and minutes: the agent-steps/s of one sweep in this process
(``--workers 1``), then of a grid of two such sweeps (other seeds) on a head and a second node
started with ``ray start`` (one CPU each), each sweep one actor. Beside each: the host's steal share
and the share of the machine other processes used. Ray's own memory is the resident memory of each
node's processes (GCS, raylet, agents, idle workers) with no actor left, and at the peak of the grid.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench grid``."""
    p = subparsers.add_parser("grid", help="kth grid of 2 sweeps on a local 2-node Ray cluster vs 1 worker; Ray memory",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="3a5m")
    p.add_argument("--method", default="idqn")
    p.add_argument("--seeds", type=int, default=8, help="seeds of each sweep")
    p.add_argument("--episodes", type=int, default=2000,
                   help="episodes of each sweep (long enough that starting the actors is a small share)")
    p.add_argument("--json", type=Path, help="write the figures here")
    p.set_defaults(func=main)


def _phase(fn) -> dict:
    """Run ``fn`` (returning agent-steps); wall time, this process tree's CPU time and host shares."""
    from protocol.counters import host_cpu_ticks, idle_share, steal_share

    before, t0, c0 = host_cpu_ticks(), time.perf_counter(), os.times()
    steps = fn()
    wall, c1, after = time.perf_counter() - t0, os.times(), host_cpu_ticks()
    return {"agent_steps": steps, "wall_s": wall, "agent_steps_per_s": steps / wall,
            "driver_cpu_s": (c1.user + c1.system) - (c0.user + c0.system),
            "host_steal_share": steal_share(before, after), "host_idle_share": idle_share(before, after)}


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    from launch.bench.ray_cluster import TwoNodeCluster, rss_mib
    from launch.sweep.backends.ray import RayBackend
    from launch.sweep.backends import LocalBackend
    from launch.sweep.grid import Cell, check_dirs, run_grid
    from launch.sweep.config import SweepConfig
    from launch.sweep.runner import prepare_dir, run_sweep
    from protocol.run_files import write_json
    from protocol.versions import versions

    import torch

    torch.set_num_threads(1)  # as kth sweep and every worker and actor

    def cfg(seed: int) -> SweepConfig:
        return SweepConfig(scenario=args.scenario, methods=[args.method], seeds=args.seeds, seed=seed,
                           episodes=args.episodes, block=max(1, args.episodes // 10))

    with tempfile.TemporaryDirectory(prefix="kth-bench-grid-") as tmp:
        tmp = Path(tmp)

        def cells(where: str) -> list[Cell]:
            out = [Cell(f"seeds-{s}", args.scenario, "bench", args.method, cfg(s), tmp / where / f"seeds-{s}")
                   for s in (args.seeds, 2 * args.seeds)]
            check_dirs(out, force=False)
            return out

        def one() -> int:
            prepare_dir(tmp / "one", cfg(args.seeds), force=False)
            return run_sweep(tmp / "one", cfg(args.seeds), progress=False).agent_steps

        single = _phase(one)
        print(f"1 sweep, 1 worker, in-process:     {single['agent_steps_per_s']:8.0f} agent-steps/s "
              f"(steal {100 * single['host_steal_share']:.1f} %, idle {100 * single['host_idle_share']:.0f} %)")
        local_cells = cells("local")

        def local_grid() -> int:
            assert run_grid(local_cells, LocalBackend(spawn=True), progress=False) == "complete"
            return sum(_summary_steps(c.out) for c in local_cells)

        local = _phase(local_grid)
        local_ratio = local["agent_steps_per_s"] / single["agent_steps_per_s"]
        print(f"grid of 2 sweeps, local processes: {local['agent_steps_per_s']:8.0f} agent-steps/s "
              f"(steal {100 * local['host_steal_share']:.1f} %, idle {100 * local['host_idle_share']:.0f} %) "
              f"= {local_ratio:.2f}x the single worker")
        cluster = TwoNodeCluster(tmp)
        os.environ.update({k: cluster.env[k] for k in ("RAY_USAGE_STATS_ENABLED", "RAY_AUTH_MODE",
                                                       "RAY_AUTH_TOKEN_PATH")})
        try:
            cluster.start()
            idle = {n: rss_mib(cluster.pids(n)) for n in cluster.nodes}
            backend = RayBackend(cluster.address)
            ray_cells = cells("ray")
            peak = dict.fromkeys(cluster.nodes, 0.0)
            cpu0 = {n: _cpu_by_pid(cluster.pids(n)) for n in cluster.nodes}
            cpu = {n: dict(c) for n, c in cpu0.items()}  # the last CPU seconds seen of every process of a node
            stop = threading.Event()

            def sample() -> None:
                while not stop.wait(0.2):
                    for n in cluster.nodes:
                        pids = cluster.pids(n)
                        peak[n] = max(peak[n], rss_mib(pids))
                        cpu[n].update(_cpu_by_pid(pids))

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()

            def grid() -> int:
                assert run_grid(ray_cells, backend, progress=False) == "complete"
                return sum(_summary_steps(c.out) for c in ray_cells)

            try:
                two = _phase(grid)
            finally:
                stop.set()
                sampler.join()
                backend.close()
            after = {n: rss_mib(cluster.pids(n)) for n in cluster.nodes}
            nodes = {c.name: sorted({s["node_ip"] + " " + s["node_id"][:8] for s in _slices(c.out, args.method)})
                     for c in ray_cells}
            actors = {s["pid"] for c in ray_cells for s in _slices(c.out, args.method)}
            node_cpu = {n: {"actors_s": sum(v - cpu0[n].get(p, 0.0) for p, v in cpu[n].items() if p in actors),
                            "ray_s": sum(v - cpu0[n].get(p, 0.0) for p, v in cpu[n].items() if p not in actors)}
                        for n in cluster.nodes}
        finally:
            cluster.stop()
    ratio = two["agent_steps_per_s"] / single["agent_steps_per_s"]
    print(f"grid of 2 sweeps on 2 Ray nodes: {two['agent_steps_per_s']:8.0f} agent-steps/s "
          f"(steal {100 * two['host_steal_share']:.1f} %, idle {100 * two['host_idle_share']:.0f} %, "
          f"driver CPU {two['driver_cpu_s']:.1f} s of {two['wall_s']:.1f} s)  = {ratio:.2f}x the single worker, "
          f"{two['agent_steps_per_s'] / local['agent_steps_per_s']:.2f}x the local-process grid")
    print(f"sweeps' nodes: {nodes}")
    actors_s = sum(c["actors_s"] for c in node_cpu.values())
    print(f"CPU seconds of the grid's {two['wall_s']:.1f} s: actors {actors_s:.1f} "
          f"({two['agent_steps'] / max(actors_s, 1e-9):.0f} agent-steps per actor CPU-s; the single worker "
          f"{single['agent_steps'] / max(single['driver_cpu_s'], 1e-9):.0f} per CPU-s), "
          + ", ".join(f"Ray's own on {n} {c['ray_s']:.1f}" for n, c in node_cpu.items())
          + f", driver {two['driver_cpu_s']:.1f}")
    for n in cluster.nodes:
        print(f"Ray's own memory, {n}: {idle[n]:.0f} MiB before the grid, {after[n]:.0f} MiB after "
              f"(peak with its actor {peak[n]:.0f} MiB)")
    if args.json:
        write_json(args.json, {"single": single, "local_grid": local, "local_ratio": local_ratio,
                               "grid": two, "ratio": ratio, "nodes": nodes, "node_cpu_s": node_cpu,
                               "ray_rss_mib": {"before": idle, "after": after, "peak_with_actors": peak},
                               "args": vars(args) | {"json": str(args.json), "func": None}, "versions": versions()})
    return 0


def _cpu_by_pid(pids: list[int]) -> dict[int, float]:
    """CPU seconds so far of each of ``pids`` still alive."""
    from protocol.counters import cpu_s_of

    out = {}
    for pid in pids:
        try:
            out[pid] = cpu_s_of([pid])
        except OSError:
            pass
    return out


def _summary_steps(out: Path) -> int:
    import json

    return json.loads((out / "summary.json").read_text())["agent_steps"]


def _slices(out: Path, method: str) -> list[dict]:
    import json

    return json.loads((out / "summary.json").read_text())["backend"][method]["slices"]
