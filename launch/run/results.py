"""The results of a run: ``summary.json`` (finished or failed), ``metrics.parquet``, the plots, the closing lines."""

from __future__ import annotations

import json
import shlex
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np

from agent_node.accounting import TRANSFER_KINDS, receivers
from env_server.mnt_core import Outcome
from launch.run.config import RunConfig
from launch.run.supervise import Child
from launch.sweep import metrics
from launch.sweep.config import DEFAULT_METHODS
from protocol import evaluation
from protocol import messages as m
from protocol.counters import peak_rss_kib
from protocol.keys import agent_name
from protocol.run_files import checkpoint_files, latest_complete, write_json
from protocol.socket_bytes import read_tcp_bytes
from protocol.versions import versions


def _switches(out: Path, names) -> dict[str, int | None]:
    """With ``--switch-episode auto``: each agent's first episode of the Boosting phase, from its ``<name>.json``
    (None: it never switched)."""
    return {name: json.loads((out / f"{name}.json").read_text())["switch_episode"] for name in names}


def _learner(out: Path, name: str) -> dict:
    """An agent's learner step (``c`` or ``torch``) and whether its process imported torch, from its ``<name>.json``."""
    a = json.loads((out / f"{name}.json").read_text())
    return {"path": a["learner_path"], "torch_imported": a["torch_imported"]}


def summarize(cfg: RunConfig, children: list[Child], wall: float, launcher_rejected: Counter,
              launcher_cpu_ms: float | None) -> dict:
    """``summary.json`` and ``metrics.parquet`` of a finished run, from the files its processes wrote."""
    out = Path(cfg.out)
    res = json.loads((out / "env_results.json").read_text())
    ep = np.load(out / "episodes.npz")
    window = slice(cfg.start_episode, cfg.end)  # the run's episodes (a from-sweep run's start at K)
    outcomes, messages = ep["outcomes"][window], ep["messages"][window]
    n, n_ep = cfg.n_agents, cfg.end - cfg.start_episode
    if len(ep["outcomes"]) != cfg.end or len(res["agents"]) != n:
        raise ValueError(f"{len(ep['outcomes'])} of {cfg.end} episodes, {len(res['agents'])} of {n} agent reports")
    agents = res["agents"]
    sent = {k: int(messages[:, i].sum()) for i, k in enumerate(TRANSFER_KINDS)}
    final = max(1, int(round(n_ep * 0.1)))
    rejected: dict[str, int] = dict(res["rejected_messages"])
    for rep in [*agents.values(), {"rejected": launcher_rejected}]:
        for k, v in rep["rejected"].items():
            rejected[k] = rejected.get(k, 0) + v
    rate = lambda o, rows=slice(None): float((outcomes[rows] == o).mean())  # noqa: E731
    summary = {
        "ok": True,
        "runtime": "kth run",
        "run_id": cfg.run_id,
        "scenario": res["scenario"],
        "method": cfg.method,
        "switch_episode": cfg.switch_episode,
        **({"switch_episodes": _switches(out, agents)} if cfg.switch_episode == "auto" else {}),
        "n_agents": n,
        "episodes": n_ep,
        "first_episode": cfg.start_episode,
        "schedule_episodes": cfg.episodes,
        "from_sweep": cfg.from_sweep,
        "resumed_at_episode": cfg.resume_episode,
        "seed": cfg.seed,
        "success_rate": rate(Outcome.TARGET),
        "final_success_rate": rate(Outcome.TARGET, slice(n_ep - final, None)),
        "mine_rate": rate(Outcome.MINE),
        "collision_rate": rate(Outcome.COLLISION),
        "timeout_rate": rate(Outcome.TIMEOUT),
        "transfer_messages": sent,
        "transfer_messages_total": sum(sent.values()),
        "transfer_messages_per_episode": {k: v / n_ep for k, v in sent.items()},
        "deliveries": int(sum(v * receivers(k, n) for k, v in sent.items())),
        "deliveries_by_kind": {k: v * receivers(k, n) for k, v in sent.items()},
        "received_messages": {k: sum(a["received"][k] for a in agents.values()) for k in TRANSFER_KINDS},
        "rejected_messages": rejected,
        "rejected_messages_by_node": {"launcher": dict(launcher_rejected), "env_server": res["rejected_messages"]}
        | {name: a["rejected"] for name, a in agents.items()},
        "advice_timeouts": sum(a["advice_timeouts"] for a in agents.values()),
        "late_replies": sum(a["late_replies"] for a in agents.values()),
        "environment_messages": {"env_server": res["env_messages"]}
        | {name: a["env_messages"] for name, a in agents.items()},
        "env_steps": res["env_steps"],
        "agent_steps": res["agent_steps"],
        "env_steps_per_s": res["env_steps_per_s"],
        "loop_s": res["loop_s"],
        "startup_s": res["startup_s"],
        "wall_s": wall,
        "learner_s": {name: a["learner_s"] for name, a in agents.items()},
        "loop_cpu_s": {"env_server": res["cpu_s"]} | {name: a["cpu_s"] for name, a in agents.items()},
        "cpu_ms_per_env_step": cpu_per_step(res, agents, launcher_cpu_ms),
        "advice_timings_ms": {name: a["timings"] for name, a in agents.items() if a["timings"]},
        "peak_rss_mib": {"launcher": peak_rss_kib() / 1024, "env_server": res["peak_rss_kib"] / 1024}
        | {name: a["peak_rss_kib"] / 1024 for name, a in agents.items()},
        "learners": {name: _learner(out, name) for name in agents},
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items() if k != "extra_args"},
        "readings": cfg.readings(),
        "processes": [{"name": c.name, "pid": c.proc.pid, "cmd": shlex.join(c.cmd)} for c in children],
        "record": str(out / "record") if cfg.record else None,
        "payload_bytes": record_bytes(out) if cfg.record else None,
        "socket_bytes": read_tcp_bytes(out),
        "versions": versions(),
    }
    if cfg.eval_every is not None:
        summary |= write_evals(cfg, ep["eval_after"], ep["eval_outcomes"])
    write_json(out / "summary.json", summary)
    table = write_metrics(cfg, outcomes, messages, ep["agent_steps"][window])
    import pyarrow.parquet as pq

    from launch.sweep import plots

    evals = pq.read_table(out / "eval.parquet") if (out / "eval.parquet").exists() else None
    plots.plot_sweep(table, out, title=f"{res['scenario']}, seed {cfg.seed} (kth run)",
                     switch_episode=cfg.switch_episode, evals=evals)
    return summary

def record_bytes(out: Path) -> dict | None:
    """Payload bytes by kind from the run's record, sent and received (None if it cannot be read)."""
    from launch.record.analysis import payload_bytes
    from protocol.recording import RecordError, open_record

    try:
        b = payload_bytes(open_record(out / "record"))
    except RecordError:
        return None
    return {"sent": b["bytes"], "received": b["bytes_received"]}


def _flags(cfg: RunConfig) -> list[str]:
    """The command-line options of the run's reading set and the overrides beyond it (``--reading-set immediate``,
    ``--size 10``, ``--lr 0.1``, ``--no-agent-sonar``)."""
    from launch.reading_sets import DEFAULT, beyond

    out = [] if cfg.reading_set == DEFAULT else ["--reading-set", cfg.reading_set]
    given = {k: v for d in (cfg.env_overrides, cfg.learner, cfg.transfer) for k, v in beyond(cfg.reading_set, d).items()}
    for key, value in given.items():
        name = key.replace("_", "-")
        if isinstance(value, bool):  # a bool option is a flag that flips its default (protocol/options.py)
            out.append(f"--{name}" if value else f"--no-{name}")
        else:
            out += [f"--{name}", ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    return out


def closing_lines(cfg: RunConfig) -> list[str]:
    """What a finished run says last: the first and last block's success, the plots, and what to run next."""
    import pyarrow.parquet as pq

    out = Path(cfg.out)
    t = pq.read_table(out / "metrics.parquet", columns=["episode_start", "episodes", "success"]).to_pydict()
    last = len(t["success"]) - 1
    span = lambda i: f"{t['episode_start'][i]}-{t['episode_start'][i] + t['episodes'][i] - 1}"  # noqa: E731
    same = shlex.join(["--scenario", cfg.scenario, "--episodes", str(cfg.episodes), "--seed", str(cfg.seed),
                       *(["--switch-episode", str(cfg.switch_episode)] if cfg.switch_episode is not None else []),
                       *_flags(cfg)])
    sweep_out = f"runs/sweep-{cfg.scenario}-{cfg.episodes}"
    methods = list(dict.fromkeys([*DEFAULT_METHODS, cfg.method]))  # the paper's four, and this run's
    replay = [
        f"  kth replay {out}                # the MCAP record: messages by kind, per episode, a timeline",
        f"  kth replay {out} --episode {cfg.episodes - 1} --render last.gif   # re-play and draw the last episode",
        f"  kth replay {out} --export-foxglove run.mcap   # the run for the Foxglove viewer",
    ] if cfg.record else ["  (kth replay needs a record: this run had --no-record)"]
    return [
        f"kth run: success per block of {cfg.block} episodes: first (episodes {span(0)}) {t['success'][0]:.3f}, "
        f"last (episodes {span(last)}) {t['success'][last]:.3f}",
        f"kth run: plots {out / 'success.png'}, {out / 'messages.png'}; table: kth report {out}",
        "next:",
        *replay,
        f"  kth scale --methods {cfg.method} --n 3,5,10 --episodes 20 --out runs/scale   # messages vs agents, real runs",
        f"  kth sweep --methods {','.join(methods)} --seeds 3 {same} --out {sweep_out}"
        f"   # the same config in the batched engine, {len(methods)} methods x 3 seeds",
    ]


def cpu_per_step(res: dict, agents: dict, launcher_cpu_ms: float | None) -> dict:
    """CPU milliseconds per env step during the episodes: every node's (the env server's includes the
    router's work), and this launcher's, measured between the first and the last progress message."""
    steps = max(res["env_steps"], 1)
    out = {"env_server": 1000.0 * res["cpu_s"] / steps}
    out |= {name: 1000.0 * a["cpu_s"] / steps for name, a in agents.items()}
    if launcher_cpu_ms is not None:
        out["launcher"] = launcher_cpu_ms
    out["total"] = sum(out.values())
    return out

def write_metrics(cfg: RunConfig, outcomes: np.ndarray, messages: np.ndarray, agent_steps: np.ndarray):
    """``metrics.parquet`` with the columns of ``kth sweep`` (one seed), of the run's episodes from
    ``cfg.start_episode`` on (blocks numbered from there); returns the table."""
    n, first = cfg.n_agents, cfg.start_episode
    tables = []
    for block, e0 in enumerate(range(0, len(outcomes), cfg.block)):
        e1 = min(e0 + cfg.block, len(outcomes))
        msg = messages[e0:e1][None]
        deliveries = (msg * np.array([receivers(k, n) for k in TRANSFER_KINDS])).sum(-1)
        tables.append(metrics.block_table(cfg.method, np.array([cfg.seed]), block, first + e0,
                                          outcomes[e0:e1][None], msg, deliveries, agent_steps[e0:e1][None]))
    return metrics.write_parquet(tables, Path(cfg.out) / "metrics.parquet")


def write_evals(cfg: RunConfig, after: np.ndarray, outcomes: np.ndarray) -> dict:
    """``eval.parquet`` (the rows of ``kth sweep``, one seed) and the summary's greedy evaluation keys."""
    if len(after) != len(evaluation.points(cfg.episodes, cfg.eval_every)):
        raise ValueError(f"{len(after)} of {len(evaluation.points(cfg.episodes, cfg.eval_every))} evaluations")
    seed = np.array([cfg.seed])
    table = metrics.write_parquet(
        [metrics.eval_table(cfg.method, seed, (int(a) - 1) // cfg.block, int(a), o[None]) for a, o in zip(after, outcomes)],
        Path(cfg.out) / "eval.parquet", metrics.EVAL_SCHEMA)
    rates = {c: np.asarray(table[c]).tolist() for c in metrics.EVAL_COLUMNS}
    final = {"eval_success_final": rates["eval_success"][-1]} if len(after) else {}
    return final | {"eval": {"every": cfg.eval_every, "episodes": cfg.eval_episodes,
                             "after_episodes": after.tolist()} | rates}


def write_failure(cfg: RunConfig, children: list[Child], progress: list[m.Progress], reason: str,
                  culprit: str | None, detected_at: float | None, wall: float) -> None:
    """``summary.json`` of a run that did not finish: what happened, how far it got, how to go on."""
    out = Path(cfg.out)
    files = checkpoint_files(map(agent_name, range(cfg.n_agents)))
    ckpt = latest_complete(out / "checkpoints", files) if cfg.checkpoint_every is not None else None
    done = progress[-1].episode + 1 if progress else cfg.resume_episode
    summary = {
        "ok": False,
        "runtime": "kth run",
        "run_id": cfg.run_id,
        "failure": reason,
        "failed_process": culprit,
        "detected_at": detected_at,  # Unix time the launcher saw the failure (before stopping the others)
        "stopped_at": time.time(),
        "exit_codes": {c.name: c.code for c in children},
        "episodes": cfg.end,
        "episodes_done": done,
        "resumed_at_episode": cfg.resume_episode,
        "checkpoint_episodes": ckpt,
        "resume": f"kth run --resume {out}" if ckpt else None,
        "wall_s": wall,
        "logs": str(out / "logs"),
        "record": str(out / "record") if cfg.record else None,
        "config": cfg.to_json(),
        "versions": versions(),
    }
    write_json(out / "summary.json", summary)
    hint = f"; go on with: kth run --resume {out}" if ckpt else ""
    print(f"kth run: {done} of {cfg.end} episodes done; {out / 'summary.json'}{hint}", file=sys.stderr)
