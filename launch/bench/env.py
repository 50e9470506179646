"""``kth bench env``: random-policy throughput of the MNT core and of the PettingZoo env.

Two figures, both wall-clock over whole episodes, the policy included:

* ``vector_agent_steps_per_s``: :class:`MNTBatch` with R fields (default 3a5m,
  R = 1000) in lockstep episodes (reset all fields, step until every field is
  done); each step observes, reads the action masks, draws actions and steps.
  Only steps of active agents count.
* ``parallel_env_steps_per_s``: ``env_server.mnt.parallel_env`` calls of
  ``step()`` per second (each steps every live agent), resets included.

The random policy is uniform over each agent's feasible actions, drawn with
numpy. Targets: >= 1,000,000 agent-steps/s and >= 10,000 env-steps/s
on the 2-core development machine. Figures per CPU-second of this process are
reported too: on a machine shared with other jobs they vary far less than the
wall-clock ones.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

from protocol.versions import versions

TARGETS = {"vector_agent_steps_per_s": 1_000_000, "parallel_env_steps_per_s": 10_000}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench env``."""
    parser = subparsers.add_parser(
        "env",
        help="random-policy throughput of the vectorised MNT core and of the PettingZoo env",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON to FILE")
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement (default 3)")
    parser.add_argument("--scenario", default="3a5m", help="scenario (default 3a5m)")
    parser.add_argument("--fields", type=int, default=1000, help="fields R of the vectorised core (default 1000)")
    parser.add_argument("--seed", type=int, default=0, help="layout and policy seed (default 0)")
    parser.set_defaults(func=run)


class UniformFeasible:
    """Random policy: each agent's action uniform over its feasible ones (numpy generator)."""

    #: 60 is divisible by every count of feasible actions 1..5, so ``draw % count`` is uniform.
    _DRAWS = 60

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._pool: list[int] = []
        table = np.full((32, self._DRAWS), 2, dtype=np.int64)
        self.choices: dict[bytes, tuple[int, ...]] = {}
        for code in range(32):
            feasible = [a for a in range(5) if code >> a & 1]
            if feasible:
                table[code] = [feasible[j % len(feasible)] for j in range(self._DRAWS)]
            mask = np.array([code >> a & 1 for a in range(5)], dtype=np.int8)
            self.choices[mask.tobytes()] = tuple(feasible) or (2,)
        self.table = table.reshape(-1)

    def batch(self, mask: np.ndarray) -> np.ndarray:
        """(R, n) actions for an (R, n, 5) bool mask (agents with no feasible action get 2)."""
        code = np.packbits(mask, axis=-1, bitorder="little")[..., 0].astype(np.int64)
        code *= self._DRAWS
        code += self.rng.integers(0, self._DRAWS, size=code.shape)
        return self.table.take(code)

    def one(self, masks: list[np.ndarray]) -> list[int]:
        """Actions for a list of int8 masks (one agent each); draws come from a pool refilled 4096 at a time."""
        out = []
        for mask in masks:
            if not self._pool:
                self._pool = self.rng.integers(0, self._DRAWS, size=4096).tolist()
            feasible = self.choices[mask.tobytes()]
            out.append(feasible[self._pool.pop() % len(feasible)])
        return out


def bench_vector(config, n_fields: int, seconds: float, seed: int) -> dict:
    """Lockstep episodes of the vectorised core; wall-clock figures."""
    from env_server.mnt_core import MNTBatch, Outcome

    batch = MNTBatch(config, n_fields)
    policy = UniformFeasible(np.random.default_rng(seed))
    seeds = seed + np.arange(n_fields)
    spent = dict.fromkeys(("reset", "observe", "action_mask", "policy", "step"), 0.0)
    calls = dict.fromkeys(spent, 0)
    clock = time.perf_counter

    def episode(ep: int, timed: bool) -> tuple[int, int]:
        agent_steps = steps = 0
        t = clock()
        batch.reset(seeds, ep)
        t1 = clock()
        if timed:
            spent["reset"] += t1 - t
            calls["reset"] += 1
        while True:
            t0 = clock()
            batch.observe()
            t1 = clock()
            mask = batch.action_mask()
            t2 = clock()
            actions = policy.batch(mask)
            t3 = clock()
            agent_steps += int(np.count_nonzero(batch.status == Outcome.ACTIVE))
            batch.step(actions)
            t4 = clock()
            steps += 1
            if timed:
                spent["observe"] += t1 - t0
                spent["action_mask"] += t2 - t1
                spent["policy"] += t3 - t2
                spent["step"] += t4 - t3
            if batch.field_done.all():
                break
        return agent_steps, steps

    episode(0, timed=False)  # warm-up: tables, caches, allocator
    total_agent_steps = total_steps = episodes = 0
    start, cpu_start = clock(), time.process_time()
    while True:
        a, s = episode(episodes + 1, timed=True)
        total_agent_steps += a
        total_steps += s
        episodes += 1
        if clock() - start >= seconds:
            break
    wall, cpu = clock() - start, time.process_time() - cpu_start
    for key in ("observe", "action_mask", "policy", "step"):
        calls[key] = total_steps
    return {
        "agent_steps_per_s": total_agent_steps / wall,
        "agent_steps_per_cpu_s": total_agent_steps / cpu if cpu > 0 else None,
        "batch_steps_per_s": total_steps / wall,
        "agent_steps": total_agent_steps,
        "batch_steps": total_steps,
        "episodes": episodes,
        "wall_s": wall,
        "cpu_s": cpu,
        "us_per_call": {k: 1e6 * spent[k] / calls[k] for k in spent if calls[k]},
    }


def bench_parallel(config, seconds: float, seed: int) -> dict:
    """PettingZoo env steps with the same random policy; wall-clock figures."""
    from env_server.mnt import MNTParallelEnv

    env = MNTParallelEnv(config)
    policy = UniformFeasible(np.random.default_rng(seed))
    clock = time.perf_counter

    def episode(first: bool) -> tuple[int, int]:
        _, infos = env.reset(seed=seed) if first else env.reset()
        steps = agent_steps = 0
        while env.agents:
            names = env.agents
            actions = dict(zip(names, policy.one([infos[name]["action_mask"] for name in names])))
            _, _, _, _, infos = env.step(actions)
            steps += 1
            agent_steps += len(actions)
        return steps, agent_steps

    episode(first=True)  # warm-up
    total_steps = total_agent_steps = episodes = 0
    start, cpu_start = clock(), time.process_time()
    while True:
        s, a = episode(first=False)
        total_steps += s
        total_agent_steps += a
        episodes += 1
        if clock() - start >= seconds:
            break
    wall, cpu = clock() - start, time.process_time() - cpu_start
    return {
        "env_steps_per_s": total_steps / wall,
        "env_steps_per_cpu_s": total_steps / cpu if cpu > 0 else None,
        "agent_steps_per_s": total_agent_steps / wall,
        "env_steps": total_steps,
        "agent_steps": total_agent_steps,
        "episodes": episodes,
        "wall_s": wall,
        "cpu_s": cpu,
    }


def run(args: argparse.Namespace) -> int:
    from env_server.mnt_core import scenario_config

    if args.seconds <= 0 or args.fields < 1:
        print("kth bench env: --seconds must be > 0 and --fields >= 1", file=sys.stderr)
        return 2
    try:
        config = scenario_config(args.scenario)
    except ValueError as exc:
        print(f"kth bench env: {exc}", file=sys.stderr)
        return 2
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    vector = bench_vector(config, args.fields, args.seconds, args.seed)
    parallel = bench_parallel(config, args.seconds, args.seed)
    result = {
        "vector_agent_steps_per_s": vector["agent_steps_per_s"],
        "parallel_env_steps_per_s": parallel["env_steps_per_s"],
        "targets": TARGETS,
        "config": {
            "scenario": config.name,
            "n_agents": config.n_agents,
            "n_mines": config.n_mines,
            "size": config.size,
            "max_steps": config.max_steps,
            "agent_sonar": config.agent_sonar,
            "reward_mode": config.reward_mode,
            "fields": args.fields,
            "seconds": args.seconds,
            "seed": args.seed,
            "policy": "uniform over feasible actions (numpy Generator)",
        },
        "vector": vector,
        "parallel_env": parallel,
        "versions": versions(),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg_1min_at_start": load},
    }
    per = vector["us_per_call"]
    print(f"MNT {config.name}, random policy over feasible actions, {args.seconds:g} s each (wall clock)")
    print(
        f"  vectorised core, R={args.fields}: {vector['agent_steps_per_s']:,.0f} agent-steps/s "
        f"(target {TARGETS['vector_agent_steps_per_s']:,}); {vector['episodes']} episodes; "
        f"{vector['agent_steps_per_cpu_s'] or 0:,.0f} per CPU-second"
    )
    print("    us per call: " + ", ".join(f"{k} {v:.0f}" for k, v in per.items()))
    print(
        f"  PettingZoo ParallelEnv: {parallel['env_steps_per_s']:,.0f} env-steps/s "
        f"(target {TARGETS['parallel_env_steps_per_s']:,}); {parallel['agent_steps_per_s']:,.0f} agent-steps/s; "
        f"{parallel['env_steps_per_cpu_s'] or 0:,.0f} env-steps per CPU-second"
    )
    if load is not None and os.cpu_count() and load > 0.5:
        print(f"  note: 1-minute load average was {load:.2f} at start; figures on a busy machine are lower")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")
        print(f"wrote {args.json}")
    return 0
