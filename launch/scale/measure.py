"""What one point of the study measured: a real run read back from its record and sockets, or the engine's count.

Every quantity is per episode of the window (K .. K+M-1). Real runs: messages sent and delivered by kind
from the MCAP record (``kth replay``'s counts), checked against ``summary.json``; payload bytes of the
transfer kinds and of everything (the record); TCP bytes every process's sockets carried (the kernel's
counters, ``sockets/<process>.json``: Zenoh's framing, batching and the environment's traffic included).
Engine: the sweep engine replays the same window from the same kept state, counting what each rule would
send (no bytes: nothing is sent).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from protocol.constants import TRANSFER_KINDS, Outcome

SENT = (*TRANSFER_KINDS, "total")
#: Bump when :func:`measure_run` counts differently: points cached by older code are measured again.
MEASURE_VERSION = 1


def measure_run(d: Path) -> dict:
    """One real run's per-episode counts (``d``: its run directory), cached in ``scale_point.json`` beside its
    ``summary.json`` (reading a record takes seconds; a run redone has another summary, so it is read again)."""
    from protocol.run_files import write_json

    key = {"version": MEASURE_VERSION, "summary_sha256": hashlib.sha256((d / "summary.json").read_bytes()).hexdigest()}
    cache = d / "scale_point.json"
    if cache.is_file():
        kept = json.loads(cache.read_text())
        if kept.get("key") == key:
            return kept["point"]
    point = _measure(d)
    write_json(cache, {"key": key, "point": point})
    return point


def _measure(d: Path) -> dict:
    """:func:`measure_run` without the cache."""
    from launch.record.analysis import payload_bytes
    from protocol.recording import OK, RX, TX, open_record

    s = json.loads((d / "summary.json").read_text())
    rec = open_record(d / "record")
    m = s["episodes"]
    sent, got = rec.counts(TX), rec.counts(RX, OK)
    b = payload_bytes(rec)
    sent_k = {k: sent.get(k, 0) for k in TRANSFER_KINDS}
    got_k = {k: got.get(k, 0) for k in TRANSFER_KINDS}
    outcomes = np.load(d / "episodes.npz")["outcomes"][s["first_episode"]:s["first_episode"] + m]
    targets = int((outcomes == Outcome.TARGET).sum())
    transfer_bytes = sum(b["bytes"].get(k, 0) for k in TRANSFER_KINDS)
    per = {f"sent_{k}": v / m for k, v in sent_k.items()} | {
        "sent_total": sum(sent_k.values()) / m,
        "delivered_total": sum(got_k.values()) / m,
        "transfer_bytes": transfer_bytes / m,
        "transfer_bytes_delivered": sum(b["bytes_received"].get(k, 0) for k in TRANSFER_KINDS) / m,
        "payload_bytes": sum(b["bytes"].values()) / m,
        "payload_bytes_received": sum(b["bytes_received"].values()) / m,
        "tcp_bytes": s["socket_bytes"]["total"]["sent"] / m if s.get("socket_bytes") else None,
        "targets": targets / m,
        "agent_steps": s["agent_steps"] / m,
    }
    return {"per_episode": per, "success_rate": s["success_rate"], "episodes": m,
            "record_equals_summary": sent_k == s["transfer_messages"] and got_k == s["received_messages"],
            "wall_s": s["wall_s"], "tcp_by_process": s.get("socket_bytes"),
            "payload_bytes_by_kind": b["bytes"]}


def engine_window(study, out: Path, n: int, method: str, k: int) -> list[dict]:
    """The engine's per-episode counts of episodes K .. K+M-1 for every seed, from the sweep's kept state
    (at K = 0 from the initial state, which needs no sweep)."""
    from agent_node.config import LearnerConfig, TransferConfig
    from env_server.mnt_core import scenario_config
    from launch.scale.study import sweep_dir
    from launch.sweep.config import SweepConfig
    from launch.sweep import state_file
    from launch.sweep.engine import SweepEngine
    from launch.sweep.runner import kept_checkpoint, load_config

    sd = sweep_dir(out, n, method)
    cfg = load_config(sd) if (sd / "config.json").is_file() else SweepConfig(
        scenario=study.scenario, methods=[method], seeds=study.seeds, seed=study.seed, episodes=study.schedule,
        block=study.block, reading_set=study.reading_set, env_overrides={"n_agents": n},
        switch_episode=study.switch_episode_of(method))
    engine = SweepEngine(scenario_config(cfg.scenario, **cfg.env_overrides), cfg.method(method), cfg.episodes,
                         cfg.seed_list, LearnerConfig(**cfg.learner), TransferConfig(**cfg.transfer))
    if k:
        engine.load_state_dict(state_file.load(kept_checkpoint(sd, method, k)))
    results = engine.run_block(k, k + study.episodes)
    m = study.episodes
    msgs = np.stack([r.messages for r in results]).sum(0)  # (S, 3)
    deliveries = np.stack([r.deliveries for r in results]).sum(0)
    steps = np.stack([r.agent_steps for r in results]).sum(0)
    targets = np.stack([(r.outcomes == Outcome.TARGET).sum(1) for r in results]).sum(0)
    rows = []
    for i, seed in enumerate(cfg.seed_list.tolist()):
        per = {f"sent_{kind}": float(msgs[i, j]) / m for j, kind in enumerate(TRANSFER_KINDS)}
        per |= {"sent_total": float(msgs[i].sum()) / m, "delivered_total": float(deliveries[i]) / m,
                "targets": float(targets[i]) / m, "agent_steps": float(steps[i]) / m}
        rows.append({"seed": seed, "per_episode": per})
    return rows
