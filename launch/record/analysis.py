"""What a run's MCAP record says: counts per kind, transfer messages per episode, a timeline, one episode.

Everything here reads a :class:`protocol.recording.Record` (a run dir or one file). Counts per kind
come from the summary statistics (no scan); per-episode counts, bytes and the timeline need one
scan of the messages (each payload's ``episode`` field). An episode is re-built from the env
server's recorded ``env/state`` messages (every step's field) and ``env/act`` messages (every
action it accepted): :func:`redrive` plays the recorded actions on a fresh ``MNTBatch`` placed at
the recorded layout and compares every step with the recorded state.
"""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from protocol import messages as m
from protocol.constants import TRANSFER_KIND_OF, TRANSFER_KINDS
from protocol.recording import CONTROL_KINDS, ENVIRONMENT_KINDS, LATE, OK, REJECTED, RX, TX, Record, RecordError, kind_name

ENV_SERVER = "env_server"


def _episode_of(data: bytes) -> int | None:
    try:
        d = msgpack.unpackb(data, raw=False)
    except Exception:
        return None
    if type(d) is not dict or d.get("t") in (m.EvalObservation.TYPE, m.EvalAction.TYPE):
        return None  # a greedy evaluation's "episode" is not a training episode
    e = d.get("episode")
    return e if type(e) is int else None


def analyse(rec: Record, timeline: str = "second", bin_s: float | None = None) -> dict:
    """Counts, bytes, transfer messages per episode and a timeline (``second`` or ``episode``) of the record."""
    out: dict = {
        "record": str(rec.root),
        "run_id": rec.run_id,
        "complete": rec.complete,
        "files": [{"file": f.path.name, "node": f.node, "messages": f.messages, "source": f.source,
                   "complete": f.complete, "note": f.note} for f in rec.files],
        "missing": list(rec.missing),
        "problems": list(rec.problems),
        "counts": _ordered(rec.counts(TX)),
        "received": _ordered(rec.counts(RX, OK)),
        "rejected": _ordered(rec.counts(RX, REJECTED)),
        "late": _ordered(rec.counts(RX, LATE)),
        "by_node": rec.by_node(),
    }
    counts, received = out["counts"], out["received"]
    out["transfer_messages"] = {k: counts.get(k, 0) for k in TRANSFER_KINDS}
    out["transfer_messages_total"] = sum(out["transfer_messages"].values())
    out["deliveries"] = {k: received.get(k, 0) for k in TRANSFER_KINDS}
    out["deliveries_total"] = sum(out["deliveries"].values())

    out |= payload_bytes(rec)
    # one scan of the sent messages: the episode of every one, the time line
    per_ep: dict[int, Counter] = defaultdict(Counter)
    ep_msgs: dict[int | None, list[int]] = defaultdict(lambda: [0, 0])
    stamps: list[tuple[int, int, bool]] = []
    for msg in rec.messages(direction=TX):
        kind = msg.channel.kind
        size = len(msg.data)
        ep = _episode_of(msg.data)
        transfer = msg.channel.type in TRANSFER_KIND_OF
        if transfer and ep is not None:
            per_ep[ep][kind] += 1
        slot = ep_msgs[ep]
        slot[0] += 1
        slot[1] += size
        stamps.append((msg.log_time, size, transfer))
    n_ep = (max(per_ep) + 1) if per_ep else 0
    eps = [e for e in ep_msgs if e is not None]
    n_ep = max(n_ep, (max(eps) + 1) if eps else 0)
    out["episodes"] = n_ep
    out["transfer_per_episode"] = [
        {"episode": e, **{k: per_ep[e].get(k, 0) for k in TRANSFER_KINDS}, "total": sum(per_ep[e].values())}
        for e in range(n_ep)]
    out["transfer_messages_per_episode"] = {k: (out["transfer_messages"][k] / n_ep if n_ep else 0.0)
                                            for k in TRANSFER_KINDS}
    if timeline == "episode":
        rows = [{"episode": e, "messages": ep_msgs[e][0] if e in ep_msgs else 0,
                 "bytes": ep_msgs[e][1] if e in ep_msgs else 0,
                 "transfer_messages": sum(per_ep[e].values()) if e in per_ep else 0} for e in range(n_ep)]
        if None in ep_msgs:
            rows.append({"episode": None, "messages": ep_msgs[None][0], "bytes": ep_msgs[None][1],
                         "transfer_messages": 0})
        out["timeline"] = {"unit": "episode", "rows": rows,
                           "note": "sent messages by the episode field of their payload; "
                                   "episode null: ready, report and stop messages"}
    else:
        out["timeline"] = _per_time(stamps, bin_s)
    return out


def payload_bytes(rec: Record) -> dict[str, dict[str, int]]:
    """Payload bytes by kind, one scan: ``bytes`` as sent (tx) and ``bytes_received`` as accepted (rx, ok).
    Payloads only: the Zenoh framing and the TCP/IP headers are not in the record (see protocol/socket_bytes.py
    for what the sockets carried)."""
    sent: Counter = Counter()
    got: Counter = Counter()
    for msg in rec.messages():
        if msg.channel.direction == TX:
            sent[msg.channel.kind] += len(msg.data)
        elif msg.channel.status == OK:
            got[msg.channel.kind] += len(msg.data)
    return {"bytes": _ordered(dict(sent)), "bytes_received": _ordered(dict(got))}


def _per_time(stamps: list[tuple[int, int, bool]], bin_s: float | None) -> dict:
    if not stamps:
        return {"unit": "second", "bin_s": bin_s or 1.0, "rows": []}
    t0 = min(s[0] for s in stamps)
    span = (max(s[0] for s in stamps) - t0) / 1e9
    if bin_s is None:  # 1 s bins, wider for long runs (at most about 60 rows)
        bin_s = 1.0 if span <= 60 else float(math.ceil(span / 60))
    n = int(span // bin_s) + 1
    rows = [{"t_s": i * bin_s, "messages": 0, "bytes": 0, "transfer_messages": 0, "transfer_bytes": 0}
            for i in range(n)]
    for t, size, transfer in stamps:
        r = rows[min(n - 1, int((t - t0) / 1e9 // bin_s))]
        r["messages"] += 1
        r["bytes"] += size
        if transfer:
            r["transfer_messages"] += 1
            r["transfer_bytes"] += size
    return {"unit": "second", "bin_s": bin_s, "t0_ns": t0, "rows": rows,
            "note": "messages as sent (tx), by the sender's log time"}


def _ordered(d: dict[str, int]) -> dict[str, int]:
    order = list(TRANSFER_KINDS) + list(ENVIRONMENT_KINDS) + list(CONTROL_KINDS)
    return {k: d[k] for k in sorted(d, key=lambda k: (order.index(k) if k in order else len(order), k))}


def compare_summary(rec_counts: dict, run_dir: Path) -> dict | None:
    """The record's transfer counts beside ``summary.json``'s (None without a summary.json)."""
    path = run_dir / "summary.json"
    if not path.is_file():
        return None
    try:
        s = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    sent, got = s.get("transfer_messages", {}), s.get("received_messages", {})
    rows = {k: {"record_sent": rec_counts["transfer_messages"][k], "summary_sent": sent.get(k),
                "record_received": rec_counts["deliveries"][k], "summary_received": got.get(k)}
            for k in TRANSFER_KINDS}
    same = all(r["record_sent"] == r["summary_sent"] and r["record_received"] == r["summary_received"]
               for r in rows.values())
    return {"kinds": rows, "match": same}


# ============================================================================ one episode
@dataclass
class Episode:
    episode: int
    states: list[m.EnvState]  # by step, 0 .. T
    actions: dict[int, dict[int, int]]  # step -> agent -> action accepted by the env server
    config: object  # MNTConfig


def env_file(rec: Record):
    for f in rec.files:
        if f.node == ENV_SERVER:
            return f
    raise RecordError(f"{rec.root}: the record has no {ENV_SERVER} file: the field was recorded there "
                      f"(env/state, env/act)")


def mnt_config(rec: Record):
    """The run's MNT config, from the env server's recorded configuration and field sizes."""
    from env_server.mnt_core import MNTConfig, scenario_config

    f = env_file(rec)
    cfg, fld = f.config, f.field
    scenario = cfg.get("scenario")
    try:
        mnt = scenario_config(scenario)
    except (ValueError, TypeError):
        mnt = None
    if mnt is None or any(getattr(mnt, k) != v for k, v in fld.items() if k != "obs_dim"):
        if not {"n_agents", "n_mines", "size", "max_steps"} <= set(fld):
            raise RecordError(f"{f.path}: scenario {scenario!r} is unknown and the field sizes are not recorded")
        mnt = MNTConfig(fld["n_agents"], fld["n_mines"], fld["size"], fld["max_steps"],
                        agent_sonar=fld.get("obs_dim", 28) == 28, name=str(scenario))
    return mnt


def _decode(data: bytes, ctx: m.Context, kind: type[m.Message]) -> m.Message:
    """A recorded message the env server accepted; a :class:`RecordError` if this kth cannot decode it."""
    try:
        return m.decode(data, ctx, kind)
    except m.MessageError as exc:
        raise RecordError(f"a recorded {kind.TYPE!r} message does not decode with this kth's wire schema "
                          f"{m.SCHEMA_VERSION} ({exc}); re-play needs a record of this schema") from None


def load_episode(rec: Record, episode: int) -> Episode:
    """Episode ``episode``'s states and accepted actions, from the env server's file."""
    mnt = mnt_config(rec)
    ctx = m.Context.of(mnt)
    states: dict[int, m.EnvState] = {}
    actions: dict[int, dict[int, int]] = defaultdict(dict)
    seen_any = set()
    for msg in rec.messages(types=("state", "act"), node=ENV_SERVER):
        ch = msg.channel
        if ch.type == "state" and ch.direction == TX:
            ep = _episode_of(msg.data)
            seen_any.add(ep)
            if ep == episode:
                st = _decode(msg.data, ctx, m.EnvState)
                states[st.step] = st
        elif ch.type == "act" and ch.direction == RX and ch.status == OK:
            if _episode_of(msg.data) == episode:
                a = _decode(msg.data, ctx, m.Action)
                actions[a.step][a.agent] = a.action
    if not states:
        have = sorted(e for e in seen_any if e is not None)
        span = f"episodes {have[0]}..{have[-1]}" if have else "no episode"
        raise RecordError(f"episode {episode} is not in the record ({span} recorded)")
    steps = sorted(states)
    if steps != list(range(len(steps))):
        missing = sorted(set(range(steps[-1] + 1)) - set(steps))
        raise RecordError(f"episode {episode}: the states of steps {missing[:10]} are not in the record (a cut file?)")
    return Episode(episode, [states[t] for t in steps], dict(actions), mnt)


def redrive(ep: Episode) -> dict:
    """Play the recorded actions on a fresh MNTBatch at the recorded layout; compare every step with the record."""
    from env_server.mnt_core import MNTBatch

    env = MNTBatch(ep.config, 1)
    s0 = ep.states[0]
    env.reset_layout(s0.positions[None], s0.target[None], s0.mines[None])
    n = ep.config.n_agents
    mismatches: list[str] = []

    def check(t: int, st: m.EnvState, reward: np.ndarray) -> None:
        for name, got, want in (("positions", env.pos[0], st.positions), ("bearings", env.bearing[0], st.bearings),
                                ("status", env.status[0], st.status), ("rewards", reward, st.rewards)):
            if not np.array_equal(np.asarray(got), np.asarray(want)):
                mismatches.append(f"step {t}: {name} {np.asarray(got).tolist()} != recorded {np.asarray(want).tolist()}")
        if bool(env.field_done[0]) != st.final:
            mismatches.append(f"step {t}: final {bool(env.field_done[0])} != recorded {st.final}")

    check(0, s0, np.zeros(n, np.float32))
    for t in range(1, len(ep.states)):
        act = np.full((1, n), 2, dtype=np.int64)
        active = env.active[0]
        for i, a in ep.actions.get(t - 1, {}).items():
            act[0, i] = a
        missing = [i for i in np.flatnonzero(active) if i not in ep.actions.get(t - 1, {})]
        if missing:
            mismatches.append(f"step {t - 1}: no recorded action of agent(s) {missing}")
        reward = env.step(act)[0]
        check(t, ep.states[t], reward)
    return {"episode": ep.episode, "steps": len(ep.states) - 1, "outcomes": env.status[0].tolist(),
            "recorded_outcomes": ep.states[-1].status.tolist(), "match": not mismatches,
            "mismatches": mismatches[:20]}


class _StateView:
    """One recorded state shaped as the one-field ``MNTBatch`` that ``env_server.render`` draws."""

    def __init__(self, config, st: m.EnvState) -> None:
        self.config, self.n_fields = config, 1
        self.x, self.y = st.positions[None, :, 0], st.positions[None, :, 1]
        self.bearing, self.status = st.bearings[None], st.status[None]
        self.target, self.mines = st.target[None], st.mines[None]
        self.t = np.array([st.step])


def render(ep: Episode, path: Path, cell: int = 28, duration_ms: int = 400) -> int:
    """Draw the episode from its recorded states: an animated GIF, or a PNG sheet of every step; the frame count."""
    from PIL import Image

    from env_server import render as r

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".png"):
        raise ValueError(f"--render {path}: give a .gif or .png file")
    title = f"{ep.config.name} episode {ep.episode}"
    frames = [Image.fromarray(r.rgb_array(_StateView(ep.config, st), 0, title, cell)) for st in ep.states]
    if suffix == ".gif":
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0)
    else:
        cols = min(6, len(frames))
        rows = -(-len(frames) // cols)
        w, h = frames[0].size
        sheet = Image.new("RGB", (cols * w, rows * h), (255, 255, 255))
        for k, fr in enumerate(frames):
            sheet.paste(fr, ((k % cols) * w, (k // cols) * h))
        sheet.save(path)
    return len(frames)


__all__ = ["analyse", "compare_summary", "load_episode", "redrive", "render", "mnt_config", "kind_name"]
