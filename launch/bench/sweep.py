"""``kth bench sweep``: the batched engine beside a plain per-agent loop, measured in one run.

See :mod:`launch.bench.sweep_throughput` for what each side does.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench sweep``."""
    p = subparsers.add_parser("sweep", help="engine agent-steps/s vs a plain per-agent torch loop, and memory",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="3a5m")
    p.add_argument("--method", default="idqn")
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--episodes", type=int, default=20,
                   help="episodes measured, after 3 of warm-up (the engine's and the plain loop's)")
    p.add_argument("--plain-seeds", type=int, default=2,
                   help="seeds of the plain loop (0, 1, ...: the same episodes every run; its rate is per agent), "
                        "an episode of it in turn with one of each one-worker engine (the same host for their "
                        "rates)")
    p.add_argument("--workers", type=int, default=None,
                   help="engine worker processes (default: the usable cores, at most --seeds), measured in turns "
                        "with a one-worker engine over --workers-episodes, and beside them a CPU-bound loop in one "
                        "process and in as many (the host's own scaling over its cores, the same turns)")
    p.add_argument("--workers-episodes", type=int, default=200,
                   help="episodes of the workers' comparison, after 3 of warm-up, in turns of kth sweep's --block "
                        "(or fewer), as a sweep runs them")
    p.add_argument("--threads", type=int, default=1, help="torch threads for both")
    p.add_argument("--repeats", type=int, default=3,
                   help="runs of each measurement (the same seeded episodes): the one-worker engines and the "
                        "plain loop in turns, the workers against one worker, 15a3m; each is its run with the least CPU "
                        "time")
    p.add_argument("--no-memory", action="store_true", help="skip the 15a3m, 30-seed peak-RSS child")
    p.add_argument("--no-15a3m", action="store_true",
                   help="skip the one-worker engine rate at 15a3m (the same seeds and episodes)")
    p.add_argument("--no-methods", action="store_true",
                   help="skip the one-worker rates of the cell's methods (and so the cell estimate)")
    p.add_argument("--cell-methods", default="idqn,metl-es,etl,kt-hybrid",
                   help="the methods of the cell whose time is estimated (each measured with one worker)")
    p.add_argument("--cell-episodes", type=int, default=100_000, help="episodes of the estimated cell")
    p.add_argument("--cell-steps", type=float, default=None,
                   help="agent-steps per seed-episode of the estimated cell (default: a range from the measured "
                        "early episodes' (an upper bound) down to, for 3a5m, the published sweep's late ones, 23.5)")
    p.add_argument("--builds", action="store_true",
                   help="also the one-worker engine of --method on each other kernel build this CPU runs "
                        "(avx512, avx2, generic; the same bits), in the same turns: which build is fastest here")
    p.add_argument("--json", type=Path, help="write the figures here")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    import torch

    from protocol.run_files import write_json
    from protocol.versions import versions
    from launch.bench.sweep_throughput import (LATE_3A5M_STEPS_PER_SEED_EPISODE, cell_estimate, engine_rate,
                                               fastest_of, host_isa, peak_rss, turns_rate)

    from launch.commands.sweep import resolve_workers
    from launch.sweep.config import SweepConfig
    from agent_node.kernel import PATH

    torch.set_num_threads(args.threads)
    isa = host_isa()
    print(f"learner step: {PATH}; host: {isa}")
    try:
        workers = resolve_workers(args.workers, args.seeds)
    except ValueError as err:
        raise SystemExit(f"kth bench sweep: error: {err}") from None
    if args.repeats < 1 or args.workers_episodes < 1:
        raise SystemExit("kth bench sweep: error: --repeats and --workers-episodes must be at least 1")
    cases = {args.method: {"method": args.method, "workers": 1}}
    from agent_node.kernel import CHOSEN_BUILD, builds

    other_builds = [b for b in builds() if b != CHOSEN_BUILD] if args.builds and PATH.startswith("c") else []
    if args.builds and not other_builds:
        print(f"--builds: no other kernel build to compare here (learner step {PATH})")
    for name in other_builds:
        cases[f"{args.method} [{name}]"] = {"method": args.method, "workers": 1, "build": name}
    labels = []
    if not args.no_methods:
        methods = [(m, None) for m in args.cell_methods.split(",")] + [("kt-hybrid", {"boost_learning": "replay"})]
        for m, transfer in methods:
            labels.append(m + ("" if transfer is None else " --boost-learning replay"))
            cases.setdefault(labels[-1], {"method": m, "transfer": transfer, "workers": 1})
    turns = fastest_of(args.repeats, turns_rate, args.scenario, cases, args.seeds, args.plain_seeds, args.episodes)
    one_worker = turns["engines"][args.method]  # in the plain loop's turns
    engines, speedup, host_scaling, spin = [one_worker], None, None, None
    turn = min(SweepConfig.block, args.workers_episodes)
    if workers > 1:
        # one worker and `workers` in turns of a sweep's block, and the host's own scaling beside them: the same host
        pair = fastest_of(args.repeats, turns_rate, args.scenario, {
            "one": {"method": args.method, "workers": 1}, "many": {"method": args.method, "workers": workers},
            "host one": {"spin": 1}, "host many": {"spin": workers}}, args.seeds, 0, args.workers_episodes, turn=turn)
        engines = [pair["engines"]["one"], pair["engines"]["many"]]
        speedup = pair["engines"]["many"]["agent_steps_per_s"] / pair["engines"]["one"]["agent_steps_per_s"]
        spin = pair["spinners"]
        host_scaling = spin["host many"]["units_per_s"] / spin["host one"]["units_per_s"]
    window = f", {args.workers_episodes} episodes"
    for e, over in [(one_worker, "")] + ([(e, window) for e in engines] if workers > 1 else []):
        print(f"engine     {args.scenario} {args.method} x{args.seeds} seeds{over}, {e['workers']} worker(s): "
              f"{e['agent_steps_per_s']:9.0f} agent-steps/s ({e['agent_steps_per_cpu_s']:.0f} per CPU-s{_share(e)}; "
              f"{_host(e)})")
    if speedup is not None:
        print(f"{workers} workers / 1 worker, wall-clock: {speedup:.2f}x (the two in turns of {turn} episodes); "
              f"the host: a CPU-bound loop in {workers} processes / in 1, the same turns: {host_scaling:.2f}x "
              f"({_host(spin['host many'])}); the engine's / the loop's: {speedup / host_scaling:.2f}")
    by_build = {name: turns["engines"][f"{args.method} [{name}]"] for name in other_builds}
    chosen_rate = one_worker["agent_steps_per_cpu_s"]
    for name, r in by_build.items():
        print(f"  build    {args.method} on {name:<8} 1 worker: {r['agent_steps_per_cpu_s']:7.0f} agent-steps per "
              f"CPU-s{_share(r)}, {r['agent_steps_per_cpu_s'] / chosen_rate:.2f} of the chosen build's ({_host(r)})")
    faster = [name for name, r in by_build.items() if r["agent_steps_per_cpu_s"] > chosen_rate]
    if faster:
        best = max(faster, key=lambda name: by_build[name]["agent_steps_per_cpu_s"])
        print(f"  the {best} build ran faster than the chosen {CHOSEN_BUILD} here: KTH_KERNEL=c-{best} makes it the "
              "one the kernel's calls run (the same bits)")
    by_method = {label: turns["engines"][label] for label in labels}
    for label, r in by_method.items():
        print(f"  method   {label:<34} 1 worker: {r['agent_steps_per_cpu_s']:7.0f} agent-steps per CPU-s{_share(r)}"
              f" ({r['agent_steps_per_seed_episode']:.1f} per seed-episode; {_host(r)})")
    if not args.no_15a3m and args.scenario != "15a3m":
        big = fastest_of(args.repeats, engine_rate, "15a3m", args.method, args.seeds, args.episodes, workers=1)
        print(f"engine     15a3m {args.method} x{args.seeds} seeds, 1 worker(s): {big['agent_steps_per_s']:9.0f} "
              f"agent-steps/s ({big['agent_steps_per_cpu_s']:.0f} per CPU-s{_share(big)}; "
              f"{_host(big)})")
    else:
        big = None
    plain = turns["plain_loop"]
    print(f"plain loop {args.scenario} x{args.plain_seeds} seeds, 1 process:  {plain['agent_steps_per_s']:9.0f} agent-steps/s "
          f"({plain['agent_steps_per_cpu_s']:.0f} per CPU-s over {plain['agent_steps']} agent-steps, "
          f"{plain['cpu_s']:.1f} CPU-s; {_host(plain)})")
    # Per CPU-second of each side's processes: what batching alone buys, less sensitive to other load.
    one = one_worker["agent_steps_per_cpu_s"] / plain["agent_steps_per_cpu_s"]
    runs = ", ".join(f"{_ratio(r, args.method):.1f}x" for r in turns["runs"])
    print(f"ratio engine (1 worker) / plain loop, per CPU-second: {one:.1f}x (each run: {runs})")
    ratio = one_worker["agent_steps_per_s"] / plain["agent_steps_per_s"]
    print(f"ratio engine (1 worker) / plain loop: {ratio:.1f}x wall-clock, {one:.1f}x per CPU-second")
    plain_cpu = plain["agent_steps_per_cpu_s"]
    for label, r in by_method.items():
        print(f"  {label:<34} / plain loop, per CPU-second: {r['agent_steps_per_cpu_s'] / plain_cpu:.1f}x")
    estimate = None
    cell = {m: by_method[m] for m in args.cell_methods.split(",") if m in by_method}
    if cell:
        lows = [args.cell_steps] if args.cell_steps else [None] + [LATE_3A5M_STEPS_PER_SEED_EPISODE] * (
            args.scenario == "3a5m")
        over = speedup or 1.0  # one worker: no speed-up
        estimate = [cell_estimate(cell, args.seeds, args.cell_episodes, over, per) for per in lows]
        hi, lo = estimate[0], estimate[-1]

        def span(key: str, unit: float) -> str:
            return f"{lo[key] / unit:.1f}" + ("" if lo is hi else f"-{hi[key] / unit:.1f}")

        if args.cell_steps:
            basis = f"{args.cell_steps} per seed-episode"
        elif lo is hi:
            basis = "the measured early episodes' length: an upper bound"
        else:
            early = max(r["agent_steps_per_seed_episode"] for r in cell.values())
            basis = (f"{LATE_3A5M_STEPS_PER_SEED_EPISODE}-{early:.1f} per seed-episode: the published sweep's late "
                     "episodes to the measured early ones")
        print(f"cell estimate: {args.scenario} {'+'.join(cell)} x{args.seeds} seeds x {args.cell_episodes} episodes: "
              f"{span('agent_steps', 1e6)} M agent-steps ({basis}), {span('cpu_s', 3600)} CPU-hours: "
              f"{span('wall_s_one_worker', 3600)} h with 1 worker, {span('wall_s_workers', 3600)} h with "
              f"{engines[-1]['workers']} (their measured {over:.2f}x wall-clock)")
    out = {"learner_kernel": PATH, "host_isa": isa, "engine": one_worker, "engine_by_workers": engines,
           "workers_speedup": speedup, "host_cores_scaling": host_scaling, "host_cores": spin,
           "engine_15a3m": big, "engine_by_method": by_method, "engine_by_build": by_build, "cell_estimate": estimate,
           "plain_loop": plain, "runs": turns["runs"], "ratio": ratio, "ratio_one_worker_per_cpu_s": one,
           "ratio_per_cpu_s": one,
           "engine_agent_steps_per_s": one_worker["agent_steps_per_s"],
           "plain_loop_agent_steps_per_s": plain["agent_steps_per_s"],
           "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"}, "versions": versions()}
    if not args.no_memory:
        rss = peak_rss("15a3m", 30)
        out["peak_rss_15a3m_30_seeds_bytes"] = rss
        print(f"peak RSS, 15a3m x30 seeds, full replay buffers: {rss / 2**30:.2f} GiB")
    if args.json:
        write_json(args.json, out)
    return 0


def _share(r: dict) -> str:
    """``, N % compiled`` when the share of CPU in the kernel's calls was measured."""
    return "" if r.get("compiled_share") is None else f", {100 * r['compiled_share']:.0f} % in compiled code"


def _host(r: dict) -> str:
    """The host's shares over a measurement: steal (the hypervisor's other guests) and idle (no process of this host;
    with one worker on 2 cores, ~50 % is the other core free)."""
    return f"host steal {100 * r['host_steal_share']:.0f} %, idle {100 * r['host_idle_share']:.0f} %"


def _ratio(run: dict, label: str) -> float:
    """Engine ``label``'s agent-steps per CPU-second over the plain loop's, in one run of :func:`turns_rate`."""
    return run["engines"][label]["agent_steps_per_cpu_s"] / run["plain_loop"]["agent_steps_per_cpu_s"]
