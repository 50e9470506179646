"""A minimal kth agent written from protocol/README.md alone: plain zenoh and msgpack, random policy, method idqn.

It joins a run as one agent beside other agents and leaves after the env server's ``stop``. An idqn agent sends
no transfer messages, so it needs no queryable and no ``exp`` subscription; everything else is here: the session,
the ready barrier, the step loop, the report and the error answer. Try it beside two agent nodes::

    python -m env_server --method idqn --episodes 5 --run-id demo --listen tcp/127.0.0.1:7447 &
    python -m agent_node --agent 0 --method idqn --episodes 5 --run-id demo --connect tcp/127.0.0.1:7447 &
    python -m agent_node --agent 1 --method idqn --episodes 5 --run-id demo --connect tcp/127.0.0.1:7447 &
    python tests/conformance_agent.py --agent 2 --episodes 5 --run-id demo --connect tcp/127.0.0.1:7447

``--fault NAME`` makes it misbehave in one way of :data:`FAULTS` (the fault-injection tests drive it so).
It exits as an agent node does: 0 after ``stop`` with ``ok: true``, 4 after one with ``ok: false``, 5 when the
env server rejected its own message fatally (a fatal ``error``, or a ``stop`` whose reason names its rejection),
3 when no ``stop`` came in time.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import random
import resource
import socket
import sys
import time
from collections import Counter
from typing import Callable

import msgpack
import zenoh

SCHEMA_VERSION = 3
BLOCK = zenoh.CongestionControl.BLOCK
#: Ways to misbehave: the step (episode 0, step FAULT_STEP) whose action goes wrong, readies, reports.
FAULTS = ("stall", "action-true", "action-7", "shared-1", "wrong-step", "conflicting-ready", "late-ready",
          "no-report", "steps-off-by-5", "empty-env-messages", "extra-row")
FAULT_STEP = 2


def encode(msg_type: str, **fields) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, "t": msg_type, **fields}, use_bin_type=True)


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def faulty_action(fault: str | None, act: dict) -> dict | None:
    """The ``act`` fields sent instead of ``act`` in the faulty step (None: no action at all)."""
    return {"stall": None, "action-true": act | {"action": True}, "action-7": act | {"action": 7},
            "shared-1": act | {"shared": 1}, "wrong-step": act | {"step": act["step"] + 1}}.get(fault, act)


def faulty_report(fault: str | None, report: dict) -> dict | None:
    """The report sent instead of ``report`` (None: no report)."""
    if fault == "no-report":
        return None
    if fault == "steps-off-by-5":
        return report | {"agent_steps": report["agent_steps"] + 5}
    if fault == "empty-env-messages":
        return report | {"env_messages": {}}
    if fault == "extra-row":
        return report | {"sent_per_episode": report["sent_per_episode"] + bytes(8 * 3)}
    return report


def run(args: argparse.Namespace, edit_report: Callable[[dict], dict] = lambda r: r) -> int:
    """Play every episode as agent ``args.agent``; 0 when the env server ends the run with ``ok: true``."""
    me = f"agent_{args.agent}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    root = f"kth/{args.run_id}"
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    sent, rng, t0 = Counter(), random.Random(args.seed), time.perf_counter()
    steps, cpu0 = 0, None
    deadline = time.monotonic() + args.timeout
    while True:  # the env server may not listen yet
        try:
            session = zenoh.open(conf)
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                print(f"{me}: no env server at {args.connect} within {args.timeout:g} s", file=sys.stderr)
                return 3
            time.sleep(0.25)
    with session:
        # publishers and subscriptions first, then the liveliness token, then the first ready
        # (keep every declared object: dropping one undeclares it)
        act = session.declare_publisher(f"{root}/env/act/{me}", congestion_control=BLOCK)
        keys = {"obs": f"env/obs/{me}", "stop": "ctl/stop", "error": f"ctl/error/{me}"}
        subs = [  # noqa: F841 (held until the end)
            session.declare_subscriber(f"{root}/{key}", lambda s, t=tag: inbox.put((t, s.payload.to_bytes())))
            for tag, key in keys.items()]
        token = session.liveliness().declare_token(f"{root}/ctl/alive/{me}")  # noqa: F841 (held until the end)
        fields = dict(agent=args.agent, scenario=args.scenario, method="idqn", switch_episode=None,
                      episodes=args.episodes, seed=args.seed, pid=os.getpid(), host=socket.gethostname(),
                      start_episode=0)
        ready = encode("ready", **fields | ({"switch_episode": 5} if args.fault == "conflicting-ready" else {}))
        while time.monotonic() < deadline:
            if cpu0 is None:  # not started: ready every 0.5 s until the first observation
                session.put(f"{root}/ctl/ready/{me}", ready, congestion_control=BLOCK)
                sent["ready_tx"] += 1
            try:
                tag, payload = inbox.get(timeout=0.5)
            except queue.Empty:
                continue
            msg = msgpack.unpackb(payload)
            if tag == "error":
                print(f"{me}: the env server rejected a {msg['about']}: {msg['reason']}", file=sys.stderr)
                if msg["fatal"]:
                    return 5
            elif tag == "stop":  # the error of a fatal rejection may come after it: the reason names it then
                print(f"{me}: stop, ok {msg['ok']}: {msg['reason']}", file=sys.stderr)
                mine = msg["reason"].startswith((f"the ready of {me} was rejected: ", f"the report of {me} was rejected: "))
                return 0 if msg["ok"] else 5 if mine else 4
            elif tag == "obs":
                sent["obs_rx"] += 1
                cpu0 = cpu_s() if cpu0 is None else cpu0
                if args.fault == "late-ready" and (msg["episode"], msg["step"]) == (1, 0):  # the run has started
                    session.put(f"{root}/ctl/ready/{me}", encode("ready", **fields | {"seed": args.seed + 1}),
                                congestion_control=BLOCK)
                    sent["ready_tx"] += 1
                if msg["active"] and not msg["final"]:
                    action = rng.choice([a for a, ok in enumerate(msg["mask"]) if ok] or [0])
                    fields_of_act = dict(episode=msg["episode"], step=msg["step"], agent=args.agent, action=action,
                                         shared=0)
                    if (msg["episode"], msg["step"]) == (0, FAULT_STEP):
                        fields_of_act = faulty_action(args.fault, fields_of_act)
                    if fields_of_act is not None:
                        act.put(encode("act", **fields_of_act))
                        sent["act_tx"] += 1
                        steps += 1
                elif msg["final"] and msg["episode"] == args.episodes - 1:  # the run's last step: report
                    report = dict(agent=args.agent, episodes=args.episodes, sent=[0, 0, 0],
                                  sent_per_episode=bytes(8 * 3 * args.episodes), received=[0, 0, 0], rejected={},
                                  advice_timeouts=0, late_replies=0, env_messages=dict(sent),
                                  peak_rss_kib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                                  wall_s=time.perf_counter() - t0, agent_steps=steps, learner_s=0.0,
                                  cpu_s=cpu_s() - cpu0, timings={})
                    report = faulty_report(args.fault, edit_report(report))
                    if report is not None:
                        session.put(f"{root}/ctl/report/{me}", encode("report", **report), congestion_control=BLOCK)
    print(f"{me}: no stop within {args.timeout:g} s", file=sys.stderr)
    return 3


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agent", type=int, required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="the env server's, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--scenario", default="3a5m")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (also seeds this agent's random policy)")
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    p.add_argument("--fault", choices=FAULTS, help="misbehave in this way (for fault-injection tests)")
    return p


if __name__ == "__main__":
    sys.exit(run(parser().parse_args()))
