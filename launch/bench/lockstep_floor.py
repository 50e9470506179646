"""The bare lockstep floor of ``kth bench run``: a run's observations and actions with no node code.

One router (this process, where the env server would be) and n client processes (the agents').
Each step the router puts an observation-sized payload to every agent on its own key and waits
for n action-sized replies, all through declared publishers with ``CongestionControl.BLOCK``, as
the nodes send. An agent can spin for ``work_us`` of CPU time before it replies, standing in for the
learners' compute measured in the real run. So the figure is what Zenoh and this machine's
scheduler allow a lockstep run of n agents with that much compute per agent-step; a real run's
shortfall against it is the nodes' own work (decoding, validation, bookkeeping, the env's step).

With ``messages`` the payloads are the wire contract's own: the router encodes a real
:class:`~protocol.messages.Observation` per agent and step (built once, only its episode and step
changed) and decodes (validates) every :class:`~protocol.messages.Action`; the agents decode the
observation and encode the action. That floor is the wire format's share of a run's cost, with no
env step, no learner glue.
"""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from protocol import messages as m
from protocol.counters import cpu_s_of, host_cpu_ticks, steal_share
from protocol.session import Outlets, default_listen, open_session

OBS_BYTES, ACT_BYTES = 180, 40  # about the sizes of an encoded Observation and Action
_ROOT = Path(__file__).resolve().parent.parent
_STOP = b"stop"
#: The field of the ``messages`` floor: 3a5m's, for any n.
_OBS_DIM, _MINES, _SIZE, _STEPS = 28, 5, 16, 30


def _context(n: int) -> m.Context:
    return m.Context(n, _OBS_DIM, _MINES, _SIZE)


def _observation(n: int, i: int, k: int) -> m.Observation:
    """Agent ``i``'s observation of lockstep step ``k``: the fields a run sends, values of the right kinds."""
    feasible = np.array([True, True, k % 2 == 0, True, True])
    obs = np.linspace(0.0, 1.0, _OBS_DIM, dtype=np.float32) * np.float32(1 + k % 7)
    return m.Observation(k // _STEPS, k % _STEPS, i, obs, feasible, feasible, True, False, np.float32(0.25), 0,
                         np.zeros(n, dtype=np.int64), np.full(n, k % _STEPS > 0))


def _agent(endpoint: str, prefix: str, i: int, work_us: float, n: int = 0) -> None:
    """One agent's side: reply to every observation after ``work_us`` of busy CPU, until ``stop``. With ``n``
    (the ``messages`` floor), decode the observation and encode a real action."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    ctx = _context(n) if n else None
    with open_session("client", connect=[endpoint]) as s:
        out = Outlets(s, [f"{prefix}/act/{i}"])
        sub = s.declare_subscriber(f"{prefix}/obs/{i}", lambda smp: inbox.put(smp.payload.to_bytes()))
        token = s.liveliness().declare_token(f"{prefix}/alive/{i}")
        reply = b"a" * ACT_BYTES
        while (payload := inbox.get()) != _STOP:
            if ctx is not None:
                obs = m.decode(payload, ctx, m.Observation)
                reply = m.encode(m.Action(obs.episode, obs.step, i, int(np.flatnonzero(obs.mask)[0]), 0))
            t = time.thread_time()  # CPU time: the learners' compute is measured so too
            while time.thread_time() - t < work_us * 1e-6:
                pass
            out.put(f"{prefix}/act/{i}", reply)
        token.undeclare()
        sub.undeclare()


def lockstep_floor(n: int, work_us: float = 0.0, steps: int = 1000, warmup: int = 50, messages: bool = False) -> dict:
    """Lockstep steps/s of a router and ``n`` agent processes exchanging a run's observations and actions
    (``messages``: real ones, encoded and decoded)."""
    listen = default_listen()
    prefix = f"kthfloor/{os.getpid()}/{time.time_ns()}"
    with open_session("peer", listen=[listen]) as s:
        replies: queue.SimpleQueue = queue.SimpleQueue()
        sub = s.declare_subscriber(f"{prefix}/act/*", lambda smp: replies.put(smp.payload.to_bytes()))
        alive: set[str] = set()
        ready = threading.Event()

        def on_token(smp) -> None:
            alive.add(str(smp.key_expr))
            if len(alive) == n:
                ready.set()

        live = s.liveliness().declare_subscriber(f"{prefix}/alive/*", on_token, history=True)
        keys = [f"{prefix}/obs/{i}" for i in range(n)]
        out = Outlets(s, keys)
        agents = [subprocess.Popen([sys.executable, "-m", "launch.bench.lockstep_floor", listen, prefix, str(i), str(work_us),
                                    str(n if messages else 0)], cwd=str(_ROOT)) for i in range(n)]
        ctx = _context(n)
        try:
            if not ready.wait(60):
                raise RuntimeError(f"only {len(alive)} of {n} floor agents came up within 60 s")
            time.sleep(0.2)
            obs = b"o" * OBS_BYTES
            observations = [_observation(n, i, 0) for i in range(n)]  # built once: the floor pays encode/decode only
            pids = [os.getpid()] + [a.pid for a in agents]
            for k in range(warmup + steps):
                if k == warmup:
                    t0, cpu0, host0 = time.perf_counter(), cpu_s_of(pids), host_cpu_ticks()
                for key, o in zip(keys, observations):
                    if messages:
                        o.episode, o.step = k // _STEPS, k % _STEPS
                    out.put(key, m.encode(o) if messages else obs)
                for _ in range(n):
                    payload = replies.get(timeout=10)
                    if messages:
                        m.decode(payload, ctx, m.Action)
            wall, cpu = time.perf_counter() - t0, cpu_s_of(pids) - cpu0
            steal = steal_share(host0, host_cpu_ticks())
            for key in keys:
                out.put(key, _STOP)
        finally:
            for a in agents:
                try:
                    a.wait(10)
                except subprocess.TimeoutExpired:
                    a.kill()
            live.undeclare()
            sub.undeclare()
    return {"n": n, "work_us": work_us, "messages": messages, "steps": steps, "steps_per_s": steps / wall,
            "step_ms": 1000.0 * wall / steps, "cpu_ms_per_step": 1000.0 * cpu / steps, "host_steal_share": steal}


if __name__ == "__main__":
    _agent(sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]))
