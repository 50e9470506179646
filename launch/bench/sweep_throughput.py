"""Throughput of the sweep engine and of a plain per-agent torch loop (for ``kth bench sweep``).

The plain loop is what a user would write first: one torch network and SGD optimizer per
agent, autograd, a per-agent replay list and one minibatch update per step, over the
PettingZoo env. Both do the same work per agent-step (act, store, one update of batch 32),
so their throughput ratio is the engine's speed-up; they are measured in turns (:func:`turns_rate`) so
that both see the same host. Peak memory of a 15a3m, 30-seed engine is measured in a child process.
"""

from __future__ import annotations

import copy
import multiprocessing as mp
import os
import platform
import queue as queue_module
import random
import time
from collections import deque
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import torch

from agent_node import kernel
from agent_node.config import TransferConfig
from agent_node.methods import make_method
from env_server.mnt_core import scenario_config
from launch.sweep.engine import SweepEngine
from launch.bench.host_cores import Spinners
from launch.sweep.backends.processes import open_engine
from protocol.counters import cpu_s_of, host_cpu_ticks, idle_share, peak_rss_kib, steal_share


def host_isa() -> str:
    """The host CPU's model and the widest instruction set the kernel has a build for (from /proc/cpuinfo)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine()
    flags = set(next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []))
    model = next((ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "")
    isa = ("AVX-512" if {"avx512f", "avx512vl", "avx512dq"} <= flags else "AVX2+FMA" if {"avx2", "fma"} <= flags
           else "x86-64 baseline" if "sse2" in flags else platform.machine())
    return f"{isa} ({model}, {os.cpu_count()} CPUs)"


#: Spin units per episode of a turn (:func:`turns_rate`'s spin cases): about a 30-seed one-worker 3a5m episode.
SPIN_UNITS_PER_EPISODE = 4


def engine_rate(scenario: str, method: str, seeds: int, episodes: int, warmup: int = 3, workers: int = 1,
                transfer: dict | None = None) -> dict:
    """Agent-steps per second of the engine (split over ``workers`` processes) over ``episodes`` after ``warmup``
    (KT-Hybrid switches at 10 % of them, so the measured episodes are past its switch), with ``transfer``'s
    TransferConfig overrides: :func:`turns_rate` of this one engine."""
    case = {"method": method, "transfer": transfer, "workers": workers}
    return turns_rate(scenario, {method: case}, seeds, 0, episodes, warmup, turn=episodes)["engines"][method]


def turns_rate(scenario: str, cases: dict[str, dict], seeds: int, plain_seeds: int, episodes: int,
               warmup: int = 3, turn: int = 1) -> dict:
    """The engines of ``cases`` (each label's ``method``, ``transfer`` overrides or None, ``workers``, and optionally
    ``build``, the kernel build its one-worker engine's calls run on: see agent_node.kernel.builds) and, with
    ``plain_seeds`` > 0, :class:`PlainLoop`, over the same ``episodes`` after ``warmup``, ``turn`` episodes of each
    in turn (one block), each side's times summed over its own turns. A case ``{"spin": n}`` is no engine but
    :class:`~launch.bench.host_cores.Spinners` of ``n`` processes, :data:`SPIN_UNITS_PER_EPISODE` units each per
    episode of a turn: the host's own scaling over its cores in the same turns.

    A shared host's speed drifts over seconds with no steal (the hypervisor's other guests on the caches and
    clocks), so rates measured one after the other move apart; taken in turns all see the same host and their
    ratios hold (but a block of one episode costs a multi-worker engine a wait for its slowest worker each
    episode, which the sweep's blocks do not). ``engines``: per label, its agent-steps, ``cpu_s`` (this process's
    own clock, to the microsecond, and its workers' ``/proc`` counters, in clock ticks; idle between their turns),
    rates, the host's steal and idle shares over its turns, and for one worker on the compiled path
    ``compiled_share``, the share of its CPU spent inside the kernel's calls (else None). ``spinners``: per spin
    label, its processes, units, ``units_per_s`` and the same times and shares. ``plain_loop``: the engines'
    figures. ``agent_steps`` (the engines' and the plain loop's), ``cpu_s`` and ``wall_s`` (every side's): for
    :func:`fastest_of`.
    """
    n_total = warmup + episodes
    sides, opened = [], []
    try:
        for label, case in cases.items():
            if "spin" in case:
                spinners = Spinners(case["spin"])
                opened.append(spinners)
                sides.append(_Side(label, spinners.pids(), False,
                                   lambda a, b, sp=spinners: sp.run((b - a) * SPIN_UNITS_PER_EPISODE), case["spin"]))
                continue
            tc = TransferConfig(**(case.get("transfer") or {}))
            engine = open_engine(scenario_config(scenario), make_method(case["method"], n_total, transfer=tc),
                                 n_total, np.arange(seeds), transfer_cfg=tc, workers=case.get("workers", 1))
            opened.append(engine)
            compiled = case.get("workers", 1) == 1 and engine.learner.path == "c"
            def run(a: int, b: int, engine=engine) -> int:
                return sum(int(r.agent_steps.sum()) for r in engine.run_block(a, b))
            sides.append(_Side(label, engine.worker_pids(), compiled,
                               _in_build(case["build"], run) if case.get("build") else run))
        if plain_seeds > 0:
            loop = PlainLoop(scenario, plain_seeds)
            sides.append(_Side("", [], False, lambda a, b: sum(loop.episode(e) for e in range(a, b))))
        for side in sides:
            side.run(0, warmup)
        sums = [{"steps": 0, "wall": 0.0, "cpu": 0.0, "kernel_ns": 0, "host": dict.fromkeys(host_cpu_ticks(), 0)}
                for _ in sides]
        if kernel.KERNEL is not None:
            kernel.KERNEL.count_cpu(True)
        for first in range(warmup, n_total, turn):
            for side, acc in zip(sides, sums):
                h0, k0 = host_cpu_ticks(), kernel.KERNEL.cpu_ns() if side.compiled else 0
                t0, c0 = time.perf_counter(), time.process_time() + cpu_s_of(side.pids)
                acc["steps"] += side.run(first, min(first + turn, n_total))
                acc["wall"] += time.perf_counter() - t0
                acc["cpu"] += time.process_time() + cpu_s_of(side.pids) - c0
                acc["kernel_ns"] += kernel.KERNEL.cpu_ns() - k0 if side.compiled else 0
                h1 = host_cpu_ticks()
                acc["host"] = {k: v + h1[k] - h0[k] for k, v in acc["host"].items()}
    finally:
        if kernel.KERNEL is not None:
            kernel.KERNEL.count_cpu(False)
        for side in opened:
            side.close()
    figures = [_figures(a["steps"], a["wall"], a["cpu"], dict.fromkeys(a["host"], 0), a["host"]) for a in sums]
    out = {"engines": {}, "spinners": {}, "plain_loop": figures[len(cases)] if plain_seeds > 0 else None}
    for side, acc, fig in zip(sides[:len(cases)], sums, figures):
        if side.spin:
            out["spinners"][side.label] = {"processes": side.spin, "units": acc["steps"],
                                           "units_per_s": acc["steps"] / acc["wall"], "wall_s": acc["wall"],
                                           "cpu_s": acc["cpu"], "host_steal_share": fig["host_steal_share"],
                                           "host_idle_share": fig["host_idle_share"]}
            continue
        case = cases[side.label]
        share = acc["kernel_ns"] / 1e9 / acc["cpu"] if side.compiled and acc["cpu"] > 0 else None
        out["engines"][side.label] = {"method": case["method"], "transfer": case.get("transfer") or {},
                                      "workers": case.get("workers", 1), "compiled_share": share,
                                      "agent_steps_per_seed_episode": acc["steps"] / (seeds * episodes), **fig}
    out |= {"agent_steps": sum(acc["steps"] for side, acc in zip(sides, sums) if not side.spin),
            "cpu_s": sum(a["cpu"] for a in sums), "wall_s": sum(a["wall"] for a in sums)}
    return out


class _Side(NamedTuple):
    """One side of :func:`turns_rate`'s turns: an engine, the plain loop, or (``spin`` > 0) that many spinners."""

    label: str
    pids: list[int]  # its worker processes, whose CPU counts as its own
    compiled: bool  # a one-worker engine on the compiled path: its kernel share is counted
    run: Callable[[int, int], int]  # episodes a .. b - 1: the agent-steps (or spin units) done
    spin: int = 0


def _in_build(isa: str, run: Callable[[int, int], int]) -> Callable[[int, int], int]:
    """``run`` with the kernel's calls on its build ``isa`` (then the chosen build again)."""
    def in_build(first: int, last: int) -> int:
        with kernel.build(isa):
            return run(first, last)
    return in_build


def _figures(steps: int, wall: float, cpu: float, host0: dict[str, int], host1: dict[str, int]) -> dict:
    """A measurement's agent-steps, times and rates, and the host's steal and idle shares over it."""
    return {"agent_steps": steps, "wall_s": wall, "cpu_s": cpu, "agent_steps_per_s": steps / wall,
            "agent_steps_per_cpu_s": steps / cpu if cpu > 0 else float("nan"),
            "host_steal_share": steal_share(host0, host1), "host_idle_share": idle_share(host0, host1)}


def fastest_of(repeats: int, measure: Callable[..., dict], *args, **kwargs) -> dict:
    """The run of ``measure(*args, **kwargs)`` (a seeded measurement: the same agent-steps every time) with the least
    CPU time of ``repeats``, with every run in ``runs``.

    The same work can take a shared host more CPU time in some minutes than in others with no steal and the other
    cores idle (what the hypervisor's other guests do to the caches and clocks); a longer window averages that in,
    the least of a few runs leaves it out.
    """
    runs = [measure(*args, **kwargs) for _ in range(repeats)]
    if len({r["agent_steps"] for r in runs}) != 1:
        raise RuntimeError(f"the repeats counted different agent-steps: {[r['agent_steps'] for r in runs]}")
    best = dict(min(runs, key=lambda r: r["cpu_s"]))
    best["runs"] = runs
    return best


#: Agent-steps per seed-episode of 3a5m late in training, any of the four methods: 23.3-24.3 in the last block
#: (episodes 19,900-19,999) of docs/results/headline/3a5m/sparse-combination's 30 seeds (its ``agent_steps``),
#: against 61.3-64.0 in its first. A cell of the paper's length spends the same share of its episodes in each
#: regime (exploration anneals over the run's own length), so its mean lies between the two.
LATE_3A5M_STEPS_PER_SEED_EPISODE = 23.5


def cell_estimate(rates: dict[str, dict], seeds: int, episodes: int, speedup: float,
                  steps_per_seed_episode: float | None = None) -> dict:
    """The time of one sweep cell (every method of ``rates``, ``seeds`` x ``episodes``) from measured engine rates.

    Each method's agent-steps are ``steps_per_seed_episode`` times seeds x episodes, or with None its measured
    agent-steps per seed-episode (early training's: an upper bound, as episodes shorten while agents learn; with
    :data:`LATE_3A5M_STEPS_PER_SEED_EPISODE` the lower bound of a 3a5m cell). KT-Hybrid's Igniting phase (10 %) is
    taken at MeTL-ES's rate when that was measured. ``speedup``: the wall-clock gain of the worker count used.
    """
    cpu_s, steps = 0.0, 0.0
    for name, r in rates.items():
        n = (steps_per_seed_episode or r["agent_steps_per_seed_episode"]) * seeds * episodes
        rate = r["agent_steps_per_cpu_s"]
        if name == "kt-hybrid" and "metl-es" in rates:
            cpu_s += 0.1 * n / rates["metl-es"]["agent_steps_per_cpu_s"] + 0.9 * n / rate
        else:
            cpu_s += n / rate
        steps += n
    return {"methods": list(rates), "seeds": seeds, "episodes": episodes, "agent_steps": steps,
            "steps_per_seed_episode": steps_per_seed_episode, "cpu_s": cpu_s,
            "wall_s_one_worker": cpu_s, "wall_s_workers": cpu_s / speedup, "speedup": speedup}


class PlainLoop:
    """The same work written per agent with torch.nn, autograd and torch.optim (no batching), one episode at a time.

    Seeded like the engine's seeds 0 .. ``seeds`` - 1: seed s's networks from ``torch.manual_seed(s)`` (the global
    generator is restored after), its env resets from ``1000 * s + episode``, the exploration from one
    ``random.Random(0)``; so every run plays the same episodes and counts the same agent-steps.
    """

    gamma, batch = 0.5, 32

    def __init__(self, scenario: str, seeds: int) -> None:
        from env_server.mnt import parallel_env

        self.cfg = cfg = scenario_config(scenario)
        self.envs, self.agents = [], []
        with torch.random.fork_rng(devices=[]):
            for s in range(seeds):
                self.envs.append(parallel_env(scenario))
                torch.manual_seed(s)
                for _ in range(cfg.n_agents):
                    net = torch.nn.Sequential(torch.nn.Linear(cfg.obs_dim, 36), torch.nn.Sigmoid(),
                                              torch.nn.Linear(36, 36), torch.nn.Sigmoid(), torch.nn.Linear(36, 5),
                                              torch.nn.Sigmoid())
                    target = copy.deepcopy(net)
                    self.agents.append({"net": net, "target": target, "buffer": deque(maxlen=10_000), "updates": 0,
                                        "opt": torch.optim.SGD(net.parameters(), lr=0.5)})
        self.rng = random.Random(0)

    def episode(self, episode: int) -> int:
        """Play ``episode`` of every seed (act, store, one update of batch 32 per agent-step); its agent-steps."""
        cfg, rng, batch, steps = self.cfg, self.rng, self.batch, 0
        for s, env in enumerate(self.envs):
            obs, infos = env.reset(seed=1000 * s + episode)
            while env.agents:
                actions = {}
                for name in env.agents:
                    ag = self.agents[s * cfg.n_agents + int(name.split("_")[1])]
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
                    ag = self.agents[s * cfg.n_agents + int(name.split("_")[1])]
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
                            y = torch.as_tensor(r, dtype=torch.float32) + self.gamma * qn * (~torch.as_tensor(done))
                        q_a = ag["net"](o).gather(1, torch.as_tensor(act).unsqueeze(1)).squeeze(1)
                        loss = ((y - q_a) ** 2).mean()
                        ag["opt"].zero_grad()
                        loss.backward()
                        ag["opt"].step()
                        ag["updates"] += 1
                        if ag["updates"] % 100 == 0:
                            ag["target"].load_state_dict(ag["net"].state_dict())
                obs, infos = next_obs, next_infos
        return steps


def _peak_rss_child(scenario: str, seeds: int, episodes: int, queue) -> None:
    torch.set_num_threads(1)
    engine = SweepEngine(scenario_config(scenario), make_method("kt-hybrid", 10, 1), 10, np.arange(seeds))
    # Fill every replay buffer completely so that the figure is the steady-state footprint.
    engine.learner.buffer.data.fill(0.5)
    for e in range(episodes):
        engine.run_episode(e)
    queue.put(peak_rss_kib() * 1024)  # VmHWM: this child's own peak, not its parent's carried over


def peak_rss(scenario: str, seeds: int, episodes: int = 2) -> int:
    """Peak RSS in bytes of a child running the engine (KT-Hybrid across its switch)."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_peak_rss_child, args=(scenario, seeds, episodes, queue))
    child.start()
    deadline = time.monotonic() + 600
    while True:
        try:
            value = queue.get(timeout=1.0)
            break
        except queue_module.Empty:
            if not child.is_alive():
                raise RuntimeError(f"the peak-RSS child exited with code {child.exitcode} before reporting") from None
            if time.monotonic() > deadline:
                child.kill()
                raise RuntimeError("the peak-RSS child did not report within 600 s") from None
    child.join(timeout=60)
    return int(value)
