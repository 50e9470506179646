"""``kth bench sweep``: the batched engine beside a plain per-agent loop, measured in one run.

The plain loop is what a user would write first: one torch network and SGD optimizer per
agent, autograd, a per-agent replay list and one minibatch update per step, over the
PettingZoo env. Both do the same work per agent-step (act, store, one update of batch 32),
so their throughput ratio is the engine's speed-up. Peak memory of a 15a3m, 30-seed engine
is measured in a child process.
"""

from __future__ import annotations

import argparse
import copy
import multiprocessing as mp
import random
import resource
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from agent_node.methods import make_method
from env_server.mnt_core import scenario_config
from launch.engine import SweepEngine
from launch.run_info import versions, write_json


def engine_rate(scenario: str, method: str, seeds: int, episodes: int, warmup: int = 3) -> dict:
    """Agent-steps per second of the engine over ``episodes`` after ``warmup`` episodes."""
    n_total = warmup + episodes
    engine = SweepEngine(scenario_config(scenario), make_method(method, n_total), n_total, np.arange(seeds))
    for e in range(warmup):
        engine.run_episode(e)
    steps, t0, c0 = 0, time.perf_counter(), time.process_time()
    for e in range(warmup, n_total):
        steps += int(engine.run_episode(e).agent_steps.sum())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"agent_steps": steps, "wall_s": wall, "cpu_s": cpu, "agent_steps_per_s": steps / wall}


def plain_loop_rate(scenario: str, seeds: int, episodes: int, warmup: int = 1) -> dict:
    """The same work written per agent with torch.nn, autograd and torch.optim (no batching)."""
    from env_server.mnt import parallel_env

    cfg = scenario_config(scenario)
    gamma, batch = 0.5, 32
    envs, agents = [], []
    for s in range(seeds):
        env = parallel_env(scenario)
        envs.append(env)
        for _ in range(cfg.n_agents):
            net = torch.nn.Sequential(torch.nn.Linear(cfg.obs_dim, 36), torch.nn.Sigmoid(), torch.nn.Linear(36, 36),
                                      torch.nn.Sigmoid(), torch.nn.Linear(36, 5), torch.nn.Sigmoid())
            target = copy.deepcopy(net)
            agents.append({"net": net, "target": target, "opt": torch.optim.SGD(net.parameters(), lr=0.5),
                           "buffer": deque(maxlen=10_000), "updates": 0})
    rng = random.Random(0)
    steps = 0
    t0 = 0.0
    for episode in range(warmup + episodes):
        if episode == warmup:
            steps, t0 = 0, time.perf_counter()
        for s, env in enumerate(envs):
            obs, infos = env.reset(seed=1000 * s + episode)
            while env.agents:
                actions = {}
                for name in env.agents:
                    ag = agents[s * cfg.n_agents + int(name.split("_")[1])]
                    mask = infos[name]["action_mask"].astype(bool)
                    with torch.no_grad():
                        q = ag["net"](torch.as_tensor(obs[name])).numpy()
                    feasible = np.flatnonzero(mask)
                    if rng.random() < 0.2:
                        actions[name] = int(rng.choice(feasible))
                    else:
                        actions[name] = int(feasible[np.argmax(q[feasible])])
                next_obs, rewards, terms, truncs, next_infos = env.step(actions)
                for name, a in actions.items():
                    ag = agents[s * cfg.n_agents + int(name.split("_")[1])]
                    nmask = next_infos[name]["action_mask"].astype(bool) if name in next_infos else np.zeros(5, bool)
                    ag["buffer"].append((obs[name], a, rewards[name], next_obs[name], nmask, terms[name]))
                    steps += 1
                    if len(ag["buffer"]) >= batch:
                        sample = [ag["buffer"][rng.randrange(len(ag["buffer"]))] for _ in range(batch)]
                        o, act, r, o2, m2, done = zip(*sample)
                        o, o2 = torch.as_tensor(np.stack(o)), torch.as_tensor(np.stack(o2))
                        with torch.no_grad():
                            qn = ag["target"](o2).masked_fill(~torch.as_tensor(np.stack(m2)), -torch.inf).amax(1)
                            qn = torch.where(torch.isfinite(qn), qn, torch.zeros_like(qn))
                            y = torch.as_tensor(r, dtype=torch.float32) + gamma * qn * (~torch.as_tensor(done))
                        q_a = ag["net"](o).gather(1, torch.as_tensor(act).unsqueeze(1)).squeeze(1)
                        loss = ((y - q_a) ** 2).mean()
                        ag["opt"].zero_grad()
                        loss.backward()
                        ag["opt"].step()
                        ag["updates"] += 1
                        if ag["updates"] % 100 == 0:
                            ag["target"].load_state_dict(ag["net"].state_dict())
                obs, infos = next_obs, next_infos
    wall = time.perf_counter() - t0
    return {"agent_steps": steps, "wall_s": wall, "agent_steps_per_s": steps / wall}


def _peak_rss_child(scenario: str, seeds: int, episodes: int, queue) -> None:
    torch.set_num_threads(1)
    engine = SweepEngine(scenario_config(scenario), make_method("kt-hybrid", 10, 1), 10, np.arange(seeds))
    # Fill every replay buffer completely so that the figure is the steady-state footprint.
    engine.learner.buffer.data.fill_(0.5)
    for e in range(episodes):
        engine.run_episode(e)
    queue.put(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


def peak_rss(scenario: str, seeds: int, episodes: int = 2) -> int:
    """Peak RSS in bytes of a child running the engine (KT-Hybrid across its switch)."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_peak_rss_child, args=(scenario, seeds, episodes, queue))
    child.start()
    value = queue.get(timeout=600)
    child.join(timeout=60)
    return int(value)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench sweep``."""
    p = subparsers.add_parser("sweep", help="engine agent-steps/s vs a plain per-agent torch loop, and memory",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="3a5m")
    p.add_argument("--method", default="idqn")
    p.add_argument("--seeds", type=int, default=30)
    p.add_argument("--episodes", type=int, default=20, help="engine episodes measured")
    p.add_argument("--plain-seeds", type=int, default=2, help="seeds of the plain loop (its rate is per agent)")
    p.add_argument("--plain-episodes", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="torch threads for both")
    p.add_argument("--no-memory", action="store_true", help="skip the 15a3m, 30-seed peak-RSS child")
    p.add_argument("--json", type=Path, help="write the figures here")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its figures."""
    torch.set_num_threads(args.threads)
    engine = engine_rate(args.scenario, args.method, args.seeds, args.episodes)
    print(f"engine     {args.scenario} {args.method} x{args.seeds} seeds: {engine['agent_steps_per_s']:9.0f} agent-steps/s")
    plain = plain_loop_rate(args.scenario, args.plain_seeds, args.plain_episodes)
    print(f"plain loop {args.scenario} x{args.plain_seeds} seeds:        {plain['agent_steps_per_s']:9.0f} agent-steps/s")
    ratio = engine["agent_steps_per_s"] / plain["agent_steps_per_s"]
    print(f"ratio engine / plain loop: {ratio:.1f}x")
    out = {"engine": engine, "plain_loop": plain, "ratio": ratio,
           "engine_agent_steps_per_s": engine["agent_steps_per_s"],
           "plain_loop_agent_steps_per_s": plain["agent_steps_per_s"],
           "config": vars(args) | {"json": str(args.json) if args.json else None}, "versions": versions()}
    if not args.no_memory:
        rss = peak_rss("15a3m", 30)
        out["peak_rss_15a3m_30_seeds_bytes"] = rss
        print(f"peak RSS, 15a3m x30 seeds, full replay buffers: {rss / 2**30:.2f} GiB")
    if args.json:
        write_json(args.json, out)
    return 0
