"""Faults, hostile input and isolation, on real processes with real Zenoh sessions (no mocks).

* hostile input on every key of a live run: dropped, counted per node and kind, the run's episodes
  unchanged (``test_hostile_input_on_every_key_...``);
* two runs at once on one machine: each gives the episodes it gives alone;
* an advisor that answers after the query timeout: the advisee goes on, the late answer is unused;
* a run across two network namespaces joined by a veth pair (env server in one, agents in the other);
* exposure: nothing of a default run listens beyond loopback; user/password and TLS via a user
  Zenoh config file (``protocol.session``, ``docs/security.md``).
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest

from test_runtime import ROOT, _kill_run, _wait_for, connect, engine, free_port

N = 3  # agents of 3a5m
AGENTS = [f"agent_{i}" for i in range(N)]
MB = 1 << 20


def start_run(out: Path, method: str, episodes: int, seed: int, run_id: str, port: int,
              *extra: str) -> subprocess.Popen:
    """``kth run`` (``python -m launch.run``) in the background, its router on ``tcp/127.0.0.1:port``."""
    return subprocess.Popen(
        [sys.executable, "-m", "launch.run", "--scenario", "3a5m", "--method", method, "--episodes", str(episodes),
         "--seed", str(seed), "--out", str(out), "--no-progress", "--run-id", run_id,
         "--listen", f"tcp/127.0.0.1:{port}", *extra], cwd=ROOT, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 300.0) -> str:
    """Wait for a run; its stderr. Kills it if it outlives ``timeout``."""
    try:
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return err


def assert_matches_engine(out: Path, method: str, episodes: int, seed: int, switch: int | None = None) -> None:
    outcomes, messages = engine(method, episodes, seed, switch)
    ep = np.load(out / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes), "episodes differ from the engine's"
    assert np.array_equal(ep["messages"], messages), "per-episode transfer messages differ from the engine's"


# =============================================================== 3. hostile input
def _ctx():
    from env_server.mnt_core import scenario_config
    from protocol import messages as m

    return m.Context.of(scenario_config("3a5m"))


def valid_samples(agent: int, episodes: int, seed: int) -> dict:
    """A well-formed message of every type naming ``agent`` (each is only ever sent mutated, or where it is
    out of place: another agent's key, a step that has ended, an episode that never comes)."""
    from protocol import messages as m

    ctx = _ctx()
    d = ctx.obs_dim
    z = np.zeros(d, np.float32)
    feas = np.array([True, True, False, True, True])
    other = (agent + 1) % N
    return {
        "obs": m.Observation(0, 0, agent, z, feas, feas, True, False, np.float32(0.0), 0, np.zeros(N, np.int64),
                              np.zeros(N, bool)),
        "act": m.Action(0, 0, agent, 1),
        "exp": m.Experience(0, 0, agent, z, 1, np.float32(-0.5), z, feas, False, 0.25),
        "skip": m.Skip(0, 0, agent),
        "query": m.AdviceQuery(0, 0, agent, "kt", z, feas, 3, 0.5),
        "reply": m.AdviceReply(0, 0, other, agent, 2, 4, 0.75),
        # switch_episode None: its wrong-type mutants are all invalid (an int one would be a valid switch)
        "ready": m.Ready(agent, "3a5m", "kt-hybrid", None, episodes, seed, 1, "intruder"),
        "report": m.Report(agent, episodes, np.zeros(3, np.int64), np.zeros((episodes, 3), np.int64),
                           np.zeros(3, np.int64), {}, 0, 0, {}, 1, 0.5, 1, 0.5, 0.5, {}),
        "stop": m.Stop(True, "forged"),
        "error": m.Error(agent, "ready", "forged", False),
        "state": m.EnvState(0, 0, np.zeros((N, 2), np.int64), np.zeros(N, np.int64), np.zeros(N, np.int64),
                            np.zeros(N, np.float32), np.array([1, 1]), np.zeros((ctx.n_mines, 2), np.int64), False),
        "progress": m.Progress(0, 1, np.zeros(N, np.int64), 1, 0.5),
    }


_WRONG = {  # values of another type than the field's
    int: ["7", 7.0, True, None, [7], b"\x07", {"x": 7}],
    float: ["0.5", 1, True, None, [0.5], b"\x00\x00\x00\x3f"],
    bool: [1, 0, "true", None, [True], 1.0],
    bytes: ["obs", [0.0, 0.0], 1.0, None, True],
    list: [b"\x01", "list", 1, None, {"a": 1}],
    str: [1, b"kt", None, ["kt"], 0.5],
    dict: [[], 1, "map", None],
    type(None): ["none", 1.5, [None]],
}


def _nan_f32(v: bytes, rng: random.Random) -> bytes:
    """``v`` (little-endian float32) with one element NaN, +inf or -inf."""
    k = rng.randrange(len(v) // 4)
    bad = struct.pack("<f", rng.choice([math.nan, math.inf, -math.inf]))
    return v[: 4 * k] + bad + v[4 * k + 4:]


def mutations(msg, rng: random.Random, others: list) -> list[tuple[str, bytes]]:
    """Malformed variants of ``msg``'s payload, each of which no decoder accepts as a message of its type."""
    from protocol import messages as m

    enc = m.encode(msg)
    base = msgpack.unpackb(enc, raw=False)
    fields = [k for k in base if k not in ("v", "t")]
    out = [("random bytes", rng.randbytes(rng.randrange(0, 300))),
           ("truncated", enc[: rng.randrange(len(enc))])]
    f = rng.choice(fields)
    d = dict(base)
    d[f] = rng.choice(_WRONG[type(base[f])])
    out.append((f"wrong type {f}", msgpack.packb(d, use_bin_type=True)))
    floats = [k for k in fields if type(base[k]) is float]
    vectors = [k for k in fields if type(base[k]) is bytes and len(base[k]) % 4 == 0 and base[k]
               and k != "sent_per_episode"]
    if floats:
        d = dict(base)
        d[rng.choice(floats)] = rng.choice([math.nan, math.inf, -math.inf])
        out.append(("non-finite float", msgpack.packb(d, use_bin_type=True)))
    if vectors:
        d = dict(base)
        k = rng.choice(vectors)
        d[k] = _nan_f32(d[k], rng)
        out.append(("non-finite vector", msgpack.packb(d, use_bin_type=True)))
    d = dict(base)
    del d[rng.choice(fields)]
    out.append(("missing field", msgpack.packb(d, use_bin_type=True)))
    out.append(("extra field", msgpack.packb(base | {"admin": True}, use_bin_type=True)))
    v = m.SCHEMA_VERSION
    out.append(("schema version", msgpack.packb(base | {"v": rng.choice([0, v - 1, v + 1, str(v), float(v), None])},
                                                use_bin_type=True)))
    out.append(("unknown type", msgpack.packb(base | {"t": rng.choice(["pickle", "", 1, None])}, use_bin_type=True)))
    out.append(("other message", m.encode(rng.choice(others))))
    out.append(("not a map", msgpack.packb(rng.choice([[1, 2, 3], "obs", 42, None, b"\x00" * 8]), use_bin_type=True)))
    return out


def receivers(key: str, root: str) -> list[tuple[str, str]]:
    """(node, message type) of every run node that decodes a put on ``key`` (and so counts it when rejected)."""
    rest = key[len(root) + 1:].split("/") if key.startswith(root + "/") else []
    if rest[:2] == ["env", "obs"] and len(rest) == 3:
        return [(rest[2], "obs")] if rest[2] in AGENTS else []
    if rest[:2] == ["env", "act"] and len(rest) == 3:
        return [("env_server", "act")]
    if rest[:1] in (["exp"], ["skip"]) and len(rest) == 2:
        return [(a, rest[0]) for a in AGENTS]
    if rest[:2] in (["ctl", "ready"], ["ctl", "report"]) and len(rest) == 3:
        return [("env_server", rest[1])]
    if rest[:2] == ["ctl", "error"] and len(rest) == 3:
        return [(rest[2], "error")] if rest[2] in AGENTS else []
    if rest == ["ctl", "stop"]:
        return [(a, "stop") for a in AGENTS]
    if rest == ["ctl", "progress"]:
        return [("launcher", "progress")]
    return []  # env/state (viewers only), other runs, unknown keys


def hostile_puts(keys, rng: random.Random, episodes: int, seed: int) -> list[tuple[str, bytes, str]]:
    """(key, payload, label) of every hostile put: malformed payloads on every key, messages out of place, huge ones."""
    from protocol import messages as m

    far = 10**6  # an episode that never comes
    puts: list[tuple[str, bytes, str]] = []
    per_key = {"obs": keys.obs, "act": keys.act, "exp": keys.exp, "skip": keys.skip, "ready": keys.ready,
               "report": keys.report, "error": keys.error}
    for i in range(N):
        s = valid_samples(i, episodes, seed)
        others = [v for k, v in s.items() if k not in ("stop", "progress")]
        for kind, key_of in per_key.items():
            key = key_of(i)
            for label, payload in mutations(s[kind], rng, [o for o in others if o.TYPE != kind]):
                puts.append((key, payload, f"{kind} {label}"))
            impostor = valid_samples((i + 1) % N, episodes, seed)[kind]  # another agent's valid message on i's key
            puts.append((key, m.encode(impostor), f"{kind} of agent_{(i + 1) % N} on {key}"))
        o = s["obs"]
        puts.append((keys.obs(i), m.encode(m.Observation(far, 0, i, o.obs, o.mask, o.feasible, True, False,
                                                         np.float32(0.0), 0, np.zeros(N, np.int64), np.zeros(N, bool))),
                     "obs of an episode that never comes"))
        puts.append((keys.act(i), m.encode(m.Action(far, 0, i, 1)), "act when none is expected"))
        puts.append((keys.exp(i), m.encode(s["exp"]), "exp of a step that has ended"))  # its own key names i
        puts.append((keys.skip(i), m.encode(s["skip"]), "skip of a step that has ended"))
        puts.append((keys.skip(i), m.encode(m.Skip(far, 0, i)), "skip of an episode that never comes"))
        e = s["exp"]
        puts.append((keys.exp(i), m.encode(m.Experience(far, 0, i, e.obs, 1, e.reward, e.next_obs, e.next_mask, False,
                                                        0.5)), "exp of an episode that never comes"))
        puts.append((keys.report(i), m.encode(s["report"]), "report before the last episode"))
    s0 = valid_samples(0, episodes, seed)
    others = [v for k, v in s0.items() if k not in ("stop", "progress")]
    for key, kind in ((keys.stop, "stop"), (keys.state, "state"), (keys.progress, "progress")):
        for label, payload in mutations(s0[kind], rng, [o for o in others if o.TYPE != kind]):
            puts.append((key, payload, f"{kind} {label}"))
    root = keys.root
    puts += [(f"{root}/exp/intruder", m.encode(s0["exp"]), "exp on a key naming no agent"),
             (f"{root}/env/act/agent_7", m.encode(m.Action(far, 0, 0, 1)), "act on a key naming no agent of the run"),
             (f"{root}/env/obs/agent_9", rng.randbytes(64), "obs of no agent"),
             ("kth/other-run/exp/agent_0", m.encode(s0["exp"]), "another run's key"),
             (f"{root}/ctl/alive/agent_0", rng.randbytes(16), "a put on a liveliness key")]
    o = s0["obs"]
    puts += [(keys.exp(0), rng.randbytes(4 * MB), "4 MiB of random bytes"),
             (keys.act(1), rng.randbytes(5 * MB), "5 MiB of random bytes"),
             (keys.obs(2), msgpack.packb(msgpack.unpackb(m.encode(o), raw=False) | {"obs": rng.randbytes(3 * MB)},
                                         use_bin_type=True), "obs with a 3 MiB vector"),
             (keys.stop, m.encode(m.Stop(False, "x" * (4 * MB))), "stop with a 4 MiB reason"),
             (keys.ready(0), msgpack.packb([0] * MB, use_bin_type=True), "an array of a million integers"),
             (keys.report(2), b"\x91" * MB + b"\x00", "a million nested arrays")]
    return puts


def hostile_queries(keys, rng: random.Random, episodes: int, seed: int) -> list[tuple[str, bytes, list[str]]]:
    """(selector, payload, agents whose queryable gets it) of every hostile advice query."""
    from protocol import messages as m

    q = valid_samples(0, episodes, seed)["query"]
    others = [v for k, v in valid_samples(0, episodes, seed).items() if k != "query"]
    out = [(keys.advice(), payload, AGENTS) for _, payload in mutations(q, rng, others)]
    out += [(keys.advice(), b"", AGENTS), (keys.advice(), rng.randbytes(4 * MB), AGENTS)]
    # a valid query of agent_0 for a step every node has ended (the advisee's own queryable would drop it uncounted)
    out += [(keys.advice(j), m.encode(q), [f"agent_{j}"]) for j in (1, 2)]
    out += [(keys.advice(0), m.encode(q), ["agent_0"])]  # in the advisor's own name
    far = m.AdviceQuery(10**6, 0, 1, "kt", q.obs, q.mask, 0, 0.0)
    out += [(keys.advice(), m.encode(far), AGENTS)]  # never answered, never kept
    return out


class HostileAdvisor:
    """A queryable on ``advice/agent_9`` that answers every advisee's get with four bad replies before dropping it:
    random bytes, a malformed reply, a valid reply of another advisor on this key, an error reply; the first get
    also gets a 3 MiB reply. Counts, per advisee, the replies each must reject."""

    def __init__(self, session, keys, rng: random.Random) -> None:
        from protocol import messages as m

        self.m, self.ctx, self.rng = m, _ctx(), rng
        self.key = keys.advice(9)
        self.lock = threading.Lock()
        self.gets: Counter[str] = Counter()
        self.expected: Counter[str] = Counter()
        self.q = session.declare_queryable(self.key, self._on_query)

    def _on_query(self, query) -> None:
        m = self.m
        try:
            msg = m.decode(query.payload.to_bytes() if query.payload is not None else b"", self.ctx, m.AdviceQuery)
        except m.MessageError:  # the fuzzer's own hostile queries on advice/*
            query.drop()
            return
        if msg.episode >= 10**6:  # the fuzzer's
            query.drop()
            return
        with self.lock:
            advisee = f"agent_{msg.advisee}"
            reply = m.AdviceReply(msg.episode, msg.step, (msg.advisee + 1) % N, msg.advisee, 0, 99, 1e9)
            payloads = [self.rng.randbytes(32), mutations(reply, self.rng, [msg])[2][1], m.encode(reply)]
            if not self.gets:
                payloads.append(self.rng.randbytes(3 * MB))
            self.gets[advisee] += 1
            self.expected[advisee] += len(payloads) + 1
        for p in payloads:
            query.reply(self.key, p)
        query.reply_err(b"no advice from here")
        query.drop()


def expected_rejections(puts, queries, advisor: HostileAdvisor, root: str) -> dict[str, Counter]:
    by_node: dict[str, Counter] = {name: Counter() for name in ["launcher", "env_server", *AGENTS]}
    for key, _, _ in puts:
        for node, kind in receivers(key, root):
            by_node[node][kind] += 1
    for _, _, targets in queries:
        for node in targets:
            by_node[node]["query"] += 1
    for node, k in advisor.expected.items():
        by_node[node]["reply"] += k
    return by_node


@pytest.mark.slow
def test_hostile_input_on_every_key_is_rejected_counted_and_the_run_goes_on(tmp_path):
    """Seeded fuzz of every key of a kt-hybrid run (Igniting shares, Boosting advises): random bytes, truncated
    msgpack, wrong types, NaN and inf, huge payloads, other agents' messages on an agent's key, stale steps, hostile
    advisor replies, foreign liveliness tokens. Every one is dropped and counted where it is received, and the
    episodes and transfer messages are the engine's."""
    import zenoh

    from protocol.keys import Keys

    port, run_id, episodes, seed, switch = free_port(), "fuzz", 14, 7, 5
    keys, rng = Keys(run_id), random.Random(20240611)
    puts = hostile_puts(keys, rng, episodes, seed)
    queries = hostile_queries(keys, rng, episodes, seed)
    proc = start_run(tmp_path, "kt-hybrid", episodes, seed, run_id, port, "--switch-episode", str(switch))
    try:
        with connect(port) as session, connect(port) as advisor_session:
            advisor = HostileAdvisor(advisor_session, keys, rng)  # declared while the agents still import torch
            episode_done = []
            sub = session.declare_subscriber(keys.progress, lambda s: episode_done.append(1),
                                             allowed_origin=zenoh.Locality.REMOTE)  # not our own hostile ones
            deadline = time.monotonic() + 180
            while len(episode_done) < 2:  # episode 1 is over: every agent acted in (1, 0), its cursor is past (0, 0)
                assert time.monotonic() < deadline and proc.poll() is None, "the run did not start"
                time.sleep(0.05)
            tokens = [session.liveliness().declare_token(f"{keys.root}/ctl/alive/{who}")
                      for who in ("agent_0", "env", "agent_7", "intruder")]
            for key, payload, _ in puts:
                session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            for selector, payload, _ in queries:
                done = threading.Event()
                session.get(selector, zenoh.handlers.Callback(lambda r: None, done.set), payload=payload,
                            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                            allowed_destination=zenoh.Locality.REMOTE, timeout=10.0)
                assert done.wait(15), f"a hostile query on {selector} was never finished by the queryables"
            for t in tokens:
                t.undeclare()  # a duplicate of a live node's token: its owner's token still stands
            injected_by = len(episode_done)
            err = finish(proc)
            sub.undeclare()
            advisor.q.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert injected_by < episodes, "the run ended before every hostile message was sent"
    summary = json.loads((tmp_path / "summary.json").read_text())
    _, messages = engine("kt-hybrid", episodes, seed, switch)
    assert sum(advisor.gets.values()) == int(messages[:, 1].sum()) > 0, "the hostile advisor did not see every get"
    expected = expected_rejections(puts, queries, advisor, keys.root)
    got = {node: Counter(v) for node, v in summary["rejected_messages_by_node"].items()}
    assert got == {node: +c for node, c in expected.items()}, (got, expected)
    total = sum(expected.values(), Counter())
    assert summary["rejected_messages"] == dict(total)
    assert summary["advice_timeouts"] == 0 and summary["late_replies"] == 0
    assert_matches_engine(tmp_path, "kt-hybrid", episodes, seed, switch)
    for node in ["env_server", *AGENTS]:  # logged once per kind, not once per message
        log = (tmp_path / "logs" / f"{node}.log").read_text()
        for kind, count in expected[node].items():
            assert log.count(f"rejected a {kind!r} message") == 1, (node, kind, count)


# ================================================================= 4. isolation
@pytest.mark.slow
def test_two_runs_at_once_give_what_each_gives_alone(tmp_path):
    """Two metl-es runs (different seeds, run ids and routers) at the same time: each equals the engine for its seed."""
    runs = [(tmp_path / "a", 3, "iso-a"), (tmp_path / "b", 4, "iso-b")]
    procs = [start_run(out, "metl-es", 8, seed, run_id, free_port()) for out, seed, run_id in runs]
    errs = [finish(p) for p in procs]
    for (out, seed, _), p, err in zip(runs, procs, errs):
        assert p.returncode == 0, err
        summary = json.loads((out / "summary.json").read_text())
        assert summary["rejected_messages"] == {} and summary["advice_timeouts"] == 0
        assert_matches_engine(out, "metl-es", 8, seed)


# ============================================================= 5. slow advisors
@pytest.mark.slow
def test_an_advisor_that_answers_after_the_timeout_is_skipped_and_its_answer_unused(tmp_path):
    """A queryable on advice/* holds its first 3 queries and answers them (a well-formed reply of another advisor)
    1 s after the 0.5 s query timeout. Those gets time out and the advisees go on with the advisors that answered;
    Zenoh drops a reply to a get that has timed out before it reaches the advisee (measured: the get's callback
    never sees it), so it is neither used, rejected nor late; the episodes are the engine's."""
    from protocol import messages as m
    from protocol.keys import Keys

    port, run_id, episodes, seed, timeout = free_port(), "late-advisor", 5, 3, 0.5
    keys, ctx = Keys(run_id), _ctx()
    answered: list[float] = []
    proc = start_run(tmp_path, "etl", episodes, seed, run_id, port, "--query-timeout", str(timeout))
    try:
        with connect(port) as session:
            timers = []

            def answer_late(query, msg, arrived: float) -> None:
                advisor = (msg.advisee + 1) % N
                reply = m.AdviceReply(msg.episode, msg.step, advisor, msg.advisee, 0, 10**6, 1e9)
                query.reply(keys.advice(advisor), m.encode(reply))
                query.drop()
                answered.append(time.monotonic() - arrived)

            def on_query(query) -> None:
                if len(timers) < 3:
                    msg = m.decode(query.payload.to_bytes(), ctx, m.AdviceQuery)
                    t = threading.Timer(timeout + 1.0, answer_late, (query, msg, time.monotonic()))
                    timers.append(t)
                    t.start()
                else:
                    query.drop()

            q = session.declare_queryable(keys.advice(9), on_query)
            err = finish(proc)
            for t in timers:
                t.join()
            q.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert len(answered) == 3 and min(answered) > timeout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["advice_timeouts"] == 3
    assert summary["late_replies"] == 0 and summary["rejected_messages"] == {}
    slowest = max(t.get("get_rtt_ms_max", 0.0) for t in summary["advice_timings_ms"].values())
    assert timeout * 1000 <= slowest < (timeout + 1.0) * 1000, "an advisee waited for the late answer"
    assert_matches_engine(tmp_path, "etl", episodes, seed)


# ============================================================== 6. several hosts
def _sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30)


@pytest.mark.slow
def test_a_run_across_two_network_namespaces(tmp_path):
    """The env server listens on 10.77.0.1 in one network namespace; the agents connect from another over a veth
    pair (two hosts as far as the network goes). The run gives the engine's episodes."""
    if shutil.which("ip") is None:
        pytest.skip("no 'ip' command (iproute2) to make network namespaces")
    tag = f"{os.getpid() % 100000}"
    ns_env, ns_agents, veth = f"kth-env-{tag}", f"kth-ag-{tag}", f"kthv{tag}"
    made: list[str] = []
    procs: list[subprocess.Popen] = []
    try:
        for ns in (ns_env, ns_agents):
            r = _sh("ip", "netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot make a network namespace: {r.stderr.strip()}")
            made.append(ns)
        steps = [("ip", "link", "add", f"{veth}a", "netns", ns_env, "type", "veth", "peer", "name", f"{veth}b",
                  "netns", ns_agents),
                 ("ip", "-n", ns_env, "addr", "add", "10.77.0.1/24", "dev", f"{veth}a"),
                 ("ip", "-n", ns_agents, "addr", "add", "10.77.0.2/24", "dev", f"{veth}b"),
                 ("ip", "-n", ns_env, "link", "set", f"{veth}a", "up"),
                 ("ip", "-n", ns_agents, "link", "set", f"{veth}b", "up"),
                 ("ip", "-n", ns_env, "link", "set", "lo", "up"),
                 ("ip", "-n", ns_agents, "link", "set", "lo", "up")]
        for cmd in steps:
            r = _sh(*cmd)
            if r.returncode != 0:
                pytest.skip(f"cannot set up the veth pair ({' '.join(cmd)}): {r.stderr.strip()}")
        ping = _sh("ip", "netns", "exec", ns_agents, "ping", "-c", "1", "-W", "5", "10.77.0.1")
        assert ping.returncode == 0 or shutil.which("ping") is None, ping.stdout + ping.stderr

        endpoint, run_id = "tcp/10.77.0.1:7447", "two-hosts"
        common = ["--scenario", "3a5m", "--episodes", "6", "--seed", "2", "--run-id", run_id, "--out", str(tmp_path)]
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        procs = [subprocess.Popen(["ip", "netns", "exec", ns_agents, sys.executable, "-m", "agent_node", "--agent",
                                   str(i), "--method", "etl", *common, "--connect", endpoint],
                                  cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True) for i in range(N)]
        procs.insert(0, subprocess.Popen(["ip", "netns", "exec", ns_env, sys.executable, "-m", "env_server", *common,
                                          "--method", "etl", "--listen", endpoint], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True))
        codes = [p.wait(240) for p in procs]
        assert codes == [0] * (N + 1), "\n".join(f"--- exit {c}\n{p.stderr.read()}" for c, p in zip(codes, procs))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for ns in made:
            _sh("ip", "netns", "del", ns)  # deletes the veth pair with it
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["ok"] and res["episodes_done"] == 6 and len(res["agents"]) == N
    assert res["config"]["listen"] == [endpoint]
    assert_matches_engine(tmp_path, "etl", 6, 2)


# ==================================================================== 7. exposure
def _socket_inodes(pid: int) -> set[int]:
    out = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(int(target[8:-1]))
    return out


def _address(hex_addr: str) -> str:
    """``0100007F:1F90`` or a 32-digit IPv6 -> ``127.0.0.1:8080`` / ``[::1]:8080``."""
    import ipaddress

    host, port = hex_addr.split(":")
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        ip = ipaddress.IPv4Address(raw[::-1])
    else:
        ip = ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
    return f"[{ip}]:{int(port, 16)}" if ip.version == 6 else f"{ip}:{int(port, 16)}"


def bound_sockets(pid: int) -> list[tuple[str, str]]:
    """(protocol, local address) of every listening TCP socket and bound UDP socket of process ``pid``."""
    inodes = _socket_inodes(pid)
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        for line in lines:
            cols = line.split()
            local, state, inode = cols[1], cols[3], int(cols[9])
            if inode in inodes and (state == "0A" if proto.startswith("tcp") else True):
                out.append((proto, _address(local)))
    return out


def _loopback(addr: str) -> bool:
    return addr.startswith("127.") or addr.startswith("[::1]:")


def test_the_socket_reader_sees_a_wildcard_listener():
    """The check below can fail: a session listening on 0.0.0.0 shows up as a non-loopback listener."""
    from protocol.session import open_session

    port = free_port()
    with open_session("peer", listen=[f"tcp/0.0.0.0:{port}"]):
        mine = bound_sockets(os.getpid())
    assert ("tcp", f"0.0.0.0:{port}") in mine and not all(_loopback(a) for _, a in mine)


@pytest.mark.slow
def test_a_default_run_listens_on_loopback_only(tmp_path):
    """Every process of a default ``kth run`` (launcher, env server, agents): each TCP listener and UDP socket is on
    127.0.0.1 or ::1; the env server (the router) listens on its port, the launcher (a client) on none."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch.run", "--method", "idqn", "--episodes", "100000", "--out", str(tmp_path),
         "--no-progress", "--no-record"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(tmp_path / "logs" / "env_server.log", "agents ready", 180)
        children = json.loads((tmp_path / "processes.json").read_text())
        pids = {"launcher": proc.pid} | {p["name"]: p["pid"] for p in children}
        sockets = {name: bound_sockets(pid) for name, pid in pids.items()}
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=180)
    finally:
        _kill_run(proc, tmp_path)
    assert set(sockets) == {"launcher", "env_server", *AGENTS}
    exposed = {name: [s for s in socks if not _loopback(s[1])] for name, socks in sockets.items()}
    assert not any(exposed.values()), exposed
    router = [a for p, a in sockets["env_server"] if p == "tcp"]  # the env server is the run's router
    assert len(router) == 1 and router[0].startswith("127.0.0.1:"), sockets["env_server"]
    assert not [a for p, a in sockets["launcher"] if p == "tcp"], sockets["launcher"]  # a client: listens on nothing


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _exchange(router_ep: str, client_ep: str, router_cfg: Path | None, client_cfg: Path | None) -> bytes | str:
    """Open a router and a client with these config files; what the router hears from the client, or the error."""
    from protocol.session import SessionError, open_session

    with open_session("peer", listen=[router_ep], config_file=router_cfg) as router:
        got = threading.Event()
        heard: list[bytes] = []
        sub = router.declare_subscriber("kth/auth-test/**", lambda s: (heard.append(s.payload.to_bytes()), got.set()))
        try:
            with open_session("client", connect=[client_ep], config_file=client_cfg) as client:
                client.put("kth/auth-test/x", b"hello")
                got.wait(5)
        except SessionError as exc:
            return str(exc)
        finally:
            sub.undeclare()
        return heard[0] if heard else "nothing heard"


def test_a_user_password_router_refuses_a_client_without_the_right_credentials(tmp_path):
    """Zenoh usrpwd: the router's dictionary_file lists user:password lines; a client sends its user and password."""
    dictionary = _write(tmp_path / "users.txt", "alice:correct-horse\n")
    router = _write(tmp_path / "router.json5", json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "router", "password": "router-secret", "dictionary_file": str(dictionary)}}}}))
    good = _write(tmp_path / "good.json5", '{transport: {auth: {usrpwd: {user: "alice", password: "correct-horse"}}}}')
    bad = _write(tmp_path / "bad.json5", '{transport: {auth: {usrpwd: {user: "alice", password: "wrong"}}}}')
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert _exchange(ep, ep, router, good) == b"hello"
    refused = _exchange(ep, ep, router, bad)
    assert isinstance(refused, str) and "refused the TLS or user/password settings" in refused, refused
    refused = _exchange(ep, ep, router, None)
    assert isinstance(refused, str) and "cannot open a Zenoh client session" in refused, refused


def test_a_tls_router_refuses_a_client_that_does_not_trust_its_certificate(tmp_path):
    """Zenoh TLS: the router listens on tls/ with listen_certificate and listen_private_key; a client that has the CA
    in root_ca_certificate connects, one without it (or over plain tcp) does not. One file with TLS and user/password
    serves the router and its clients alike (what a kth run would pass to every process)."""
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make a test certificate")

    def ssl(*args: str) -> None:
        r = subprocess.run(["openssl", *args], cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "1",
        "-subj", "/CN=kth test CA")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    _write(tmp_path / "ext.cnf", "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    ssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "router.pem", "-days", "1", "-extfile", "ext.cnf")
    router = _write(tmp_path / "router.json5", json.dumps({"transport": {"link": {"tls": {
        "listen_certificate": str(tmp_path / "router.pem"), "listen_private_key": str(tmp_path / "router.key")}}}}))
    client = _write(tmp_path / "client.json5", json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(tmp_path / "ca.pem")}}}}))
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    assert _exchange(ep, f"tls/localhost:{port}", router, client) == b"hello"
    assert _exchange(ep, ep, router, client) == b"hello"
    for client_ep, cfg in ((ep, None), (f"tcp/127.0.0.1:{port}", client)):
        result = _exchange(ep, client_ep, router, cfg)
        assert isinstance(result, str) and "cannot open a Zenoh client session" in result, result

    _write(tmp_path / "users.txt", "alice:correct-horse\n")
    both = _write(tmp_path / "run.json5", json.dumps({"transport": {
        "auth": {"usrpwd": {"user": "alice", "password": "correct-horse",
                            "dictionary_file": str(tmp_path / "users.txt")}},
        "link": {"tls": {"listen_certificate": str(tmp_path / "router.pem"),
                         "listen_private_key": str(tmp_path / "router.key"),
                         "root_ca_certificate": str(tmp_path / "ca.pem")}}}}))
    ep = f"tls/127.0.0.1:{free_port()}"
    assert _exchange(ep, ep, both, both) == b"hello"
    result = _exchange(ep, ep, both, client)  # trusts the certificate, has no credentials
    assert isinstance(result, str) and "cannot open a Zenoh client session" in result, result


@pytest.mark.parametrize("text,needle", [
    (None, "no such file"),
    ("{ transport: ", "is not valid"),
    ('{transport: {auth: {usrpwd: {usr: "alice"}}}}', "unknown field `usr`"),
    ('{mode: "router"}', "sets 'mode'"),
    ('{listen: {endpoints: ["tcp/0.0.0.0:7447"]}}', "sets 'listen/endpoints'"),
    ('{connect: {endpoints: ["tcp/10.0.0.1:7447"]}}', "sets 'connect/endpoints'"),
    ('{scouting: {multicast: {enabled: true}}}', "sets 'scouting/multicast/enabled'"),
])
def test_a_bad_zenoh_config_file_is_a_clear_session_error(tmp_path, text, needle):
    from protocol.session import SessionError, make_config

    path = tmp_path / "zenoh.json5"
    if text is not None:
        path.write_text(text)
    with pytest.raises(SessionError, match="Zenoh config file") as info:
        make_config("client", connect=["tcp/127.0.0.1:7447"], config_file=path)
    assert needle in str(info.value)


def test_a_zenoh_config_file_keeps_its_settings_and_gets_the_nodes_endpoints(tmp_path):
    from protocol.session import make_config

    path = _write(tmp_path / "zenoh.json5", '{transport: {auth: {usrpwd: {user: "alice", password: "pw"}}}}')
    cfg = make_config("client", connect=["tcp/10.0.0.1:7447"], config_file=path)
    assert json.loads(cfg.get_json("transport/auth/usrpwd"))["user"] == "alice"
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
