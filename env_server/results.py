"""What the env server writes with ``--out`` (docs/protocol.md, "What the nodes write"): its results and every report."""

from __future__ import annotations

import os
import socket
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from protocol import messages as m
from protocol.constants import TRANSFER_KINDS
from protocol.counters import peak_rss_kib
from protocol.keys import agent_name
from protocol.run_files import write_json


def results(server: Any, ok: bool) -> dict:
    """``env_results.json`` of :class:`env_server.node.EnvServer` ``server``: outcome and the stop's reason,
    throughput, counters, and every accepted report."""
    cfg, done = server.cfg, server.episodes_done
    return {
        "ok": ok,
        "reason": server.reason,
        "run_id": cfg.run_id,
        "scenario": server.mnt.name,
        "n_agents": server.n,
        "episodes": cfg.episodes,
        "episodes_done": done,
        "seed": cfg.seed,
        "method": server.method.name,
        "switch_episode": server.method.switch_episode,
        "env_steps": int(server.steps[:done].sum()),
        "agent_steps": int(server.agent_steps[:done].sum()),
        "startup_s": server.startup_s,
        "loop_s": server.loop_s,
        "resumed_at_episode": cfg.resume_episode,
        "env_steps_per_s": int(server.steps[cfg.resume_episode:done].sum()) / server.loop_s if server.loop_s > 0 else 0.0,
        "env_messages": server.traffic.counts(),
        "rejected_messages": dict(server.traffic.rejected),
        "peak_rss_kib": peak_rss_kib(),
        "cpu_s": server.loop_cpu_s,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "agents": {agent_name(i): report_dict(r) for i, r in sorted(server.reports.items())},
    }


def write_results(server: Any, ok: bool) -> None:
    """``env_results.json`` and ``episodes.npz`` in ``server.cfg.out`` (nothing without ``--out``)."""
    if server.cfg.out is None:
        return
    out, done, n = Path(server.cfg.out), server.episodes_done, server.n
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "env_results.json", results(server, ok))
    per_agent = np.zeros((n, server.cfg.episodes, len(TRANSFER_KINDS)), dtype=np.int64)
    for i, r in server.reports.items():
        per_agent[i, : r.episodes] = r.sent_per_episode
    np.savez(out / "episodes.npz", outcomes=server.outcomes[:done], steps=server.steps[:done],
             agent_steps=server.agent_steps[:done], messages=per_agent.sum(0)[:done],
             messages_per_agent=per_agent[:, :done], reports_complete=np.array(len(server.reports) == n),
             **server.evals.arrays())


def report_dict(r: m.Report) -> dict:
    """A report as JSON (without the per-episode array, which goes to ``episodes.npz``)."""
    return {
        "sent": dict(zip(TRANSFER_KINDS, map(int, r.sent))),
        "received": dict(zip(TRANSFER_KINDS, map(int, r.received))),
        "rejected": dict(r.rejected),
        "advice_timeouts": r.advice_timeouts,
        "late_replies": r.late_replies,
        "env_messages": dict(r.env_messages),
        "peak_rss_kib": r.peak_rss_kib,
        "wall_s": r.wall_s,
        "agent_steps": r.agent_steps,
        "learner_s": r.learner_s,
        "cpu_s": r.cpu_s,
        "timings": dict(r.timings),
        "episodes": r.episodes,
    } | ({"switch_episode": r.switch_episode} if r.auto_switch else {})
