"""``kth bench run``: lockstep env-steps/s of ``kth run`` per n and method, beside a Zenoh floor.

In the same invocation it measures the Zenoh floor between two processes connected the way the
nodes are (both clients of a router in a third session): the median round trip of one
``get``/reply, and of one pub/sub ping-pong (its half is the two-hop one-way floor, one message
client -> router -> client). Then it runs real ``kth run``s for n = 3, 5, 10, 15 (scenarios
3a5m, 5a10m, 10a5m, 15a3m) and each method, and reports env-steps/s, the per-step time, the
learners' own compute per step (CPU time inside learner calls: the larger of the slowest agent's
and all agents' shared over the cores), the rest (communication, the nodes' own Python and
scheduling) in units of the two-hop floor, the CPU time of all processes per step, advice
timeouts, the peak RSS of the agent processes with their learner step (the compiled kernel ``c`` or
``torch``) and whether they imported torch, and the host's steal time during the run (the
share of CPU time the hypervisor gave to other machines: on this shared host it swings from 0
to 50 %, and every figure with it).

After the first run of each (n, method) it measures the bare lockstep floor
(:mod:`launch.bench.lockstep_floor`): a run's observation and action messages (not its transfer
messages) between n + 1 processes with no node code, once without compute, once with each agent spinning for the
learners' measured CPU per agent-step, and once more so with the wire contract's real Observation and
Action messages encoded and decoded. That is what the middleware, the wire format and the host allow;
the real run's shortfall against the last is the nodes' own work (the env's step, the learners' glue).

With ``--record both`` (the default) every (n, method) runs with and without MCAP recording
(``--repeats`` pairs, the order alternating), and the recording's cost is the ratio of the
medians, within the same invocation on the same machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from agent_node.methods import METHOD_NAMES
from protocol.counters import host_cpu_ticks, steal_share
from protocol.session import CONGESTION, default_listen, open_session
from protocol.versions import versions

SCENARIO_OF_N = {3: "3a5m", 5: "5a10m", 10: "10a5m", 15: "15a3m"}
_ROOT = Path(__file__).resolve().parent.parent


def _echo(endpoint: str, prefix: str) -> None:
    """The far end of the floor measurement: a queryable and a pub/sub echo (a client of ``endpoint``)."""
    with open_session("client", connect=[endpoint]) as s:
        pong = s.declare_keyexpr(f"{prefix}/pong")
        s.declare_subscriber(f"{prefix}/ping", lambda smp: s.put(pong, smp.payload, congestion_control=CONGESTION))

        def on_query(q):
            with q:
                q.reply(f"{prefix}/q/echo", q.payload)

        s.declare_queryable(f"{prefix}/q/echo", on_query)
        token = s.liveliness().declare_token(f"{prefix}/alive")
        sys.stdin.read()  # until the parent closes our stdin
        token.undeclare()


def zenoh_floor(rounds: int = 2000, payload: int = 200) -> dict:
    """Median round trips (us) of get/reply and pub/sub ping-pong between this process and an echo process."""
    import zenoh

    listen = default_listen()
    prefix = f"kthbench/{int(time.time() * 1e6)}"
    with open_session("peer", listen=[listen]), open_session("client", connect=[listen]) as s:
        seen = threading.Event()
        live = s.liveliness().declare_subscriber(f"{prefix}/alive", lambda smp: seen.set(), history=True)
        echo = subprocess.Popen([sys.executable, "-m", "launch.bench.run", "--echo", listen, prefix],
                                stdin=subprocess.PIPE, cwd=str(_ROOT))
        try:
            if not seen.wait(60):
                raise RuntimeError("the echo process did not come up within 60 s")
            time.sleep(0.2)
            got = threading.Semaphore(0)
            sub = s.declare_subscriber(f"{prefix}/pong", lambda smp: got.release())
            ping = s.declare_keyexpr(f"{prefix}/ping")
            data = b"x" * payload
            pubsub = []
            for i in range(rounds + 100):
                t0 = time.perf_counter()
                s.put(ping, data, congestion_control=CONGESTION)
                if not got.acquire(timeout=5):
                    raise RuntimeError("pub/sub echo lost a message")
                pubsub.append(time.perf_counter() - t0)
            getrt = []
            for i in range(rounds + 100):
                done = threading.Event()
                t0 = time.perf_counter()
                s.get(f"{prefix}/q/echo", zenoh.handlers.Callback(lambda r: None, done.set), payload=data,
                      target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=5,
                      congestion_control=CONGESTION)
                if not done.wait(6):
                    raise RuntimeError("get/reply did not finish")
                getrt.append(time.perf_counter() - t0)
            sub.undeclare()
        finally:
            echo.stdin.close()
            echo.wait(10)
            live.undeclare()
    ps, gr = statistics.median(pubsub[100:]) * 1e6, statistics.median(getrt[100:]) * 1e6
    return {"get_reply_roundtrip_us": gr, "pubsub_roundtrip_us": ps, "two_hop_one_way_us": ps / 2,
            "rounds": rounds, "payload_bytes": payload}


def bench_one(n: int, method: str, episodes: int, seed: int, work: Path, record: bool = True) -> dict:
    """One real ``kth run`` (recording its messages or not); its throughput, the learners' compute and memory."""
    scenario = SCENARIO_OF_N[n]
    out = work / f"{scenario}-{method}-{'rec' if record else 'norec'}"
    cmd = [sys.executable, "-m", "launch.run", "--scenario", scenario, "--method", method, "--episodes",
           str(episodes), "--seed", str(seed), "--out", str(out), "--force", "--no-progress"]
    if not record:
        cmd.append("--no-record")
    t0, host0 = time.perf_counter(), host_cpu_ticks()
    proc = subprocess.run(cmd, cwd=str(_ROOT), capture_output=True, text=True)
    steal = steal_share(host0, host_cpu_ticks())
    if proc.returncode != 0:
        return {"n": n, "scenario": scenario, "method": method, "record": record, "ok": False,
                "error": proc.stderr[-2000:]}
    s = json.loads((out / "summary.json").read_text())
    res = json.loads((out / "env_results.json").read_text())
    write_cpu = _record_cpu(out) if record else None
    steps = max(s["env_steps"], 1)
    step_ms = 1000.0 / s["env_steps_per_s"]
    learner = [a["learner_s"] * 1000.0 / steps for a in res["agents"].values()]
    cores = os.cpu_count() or 1
    # The learners' own compute bounds a step from below by the slowest learner and by all of them
    # sharing the cores; what is left is communication, the nodes' own Python and scheduling.
    compute_ms = max(max(learner), sum(learner) / cores)
    agent_rss = [v for k, v in s["peak_rss_mib"].items() if k.startswith("agent_")]
    learners = s["learners"].values()
    return {
        "n": n, "scenario": scenario, "method": method, "record": record, "ok": True, "episodes": episodes,
        "env_steps": s["env_steps"], "env_steps_per_s": s["env_steps_per_s"], "step_ms": step_ms,
        "learner_ms_per_step_max": max(learner), "learner_ms_per_step_sum": sum(learner), "cores": cores,
        "learner_ms_per_step": compute_ms, "other_ms_per_step": step_ms - compute_ms,
        "transfer_messages": s["transfer_messages"], "advice_timeouts": s["advice_timeouts"],
        "cpu_ms_per_env_step": s["cpu_ms_per_env_step"],
        "max_agent_rss_mib": max(agent_rss), "env_server_rss_mib": s["peak_rss_mib"]["env_server"],
        "agent_learner": ",".join(sorted({a["path"] for a in learners})),
        "agent_torch_imported": any(a["torch_imported"] for a in learners),
        "wall_s": time.perf_counter() - t0, "host_steal_share": steal,
        "record_write_cpu_s": write_cpu,
        "loop_cpu_s_total": sum(s["loop_cpu_s"].values()),
    }


def _record_cpu(run_dir: Path) -> float | None:
    """CPU seconds the processes' recorders spent packing and writing (their ``kth.recorder`` metadata)."""
    from protocol.recording import RecordError, open_record

    try:
        rec = open_record(run_dir)
    except RecordError:
        return None
    vals = [f.metadata.get("kth.recorder", {}).get("write_cpu_s") for f in rec.files]
    return sum(float(v) for v in vals) if vals and None not in vals else None


def recording_cost(rows: list[dict]) -> list[dict]:
    """Per (n, method): throughput and CPU per env step with recording over without.

    Runs come in adjacent (without, with) pairs in alternating order, so each pair's ratio cancels
    the slow drift of a shared machine's load; the figure is the median of the pair ratios (beside
    the ratio of the medians). The recorders' own CPU (their ``kth.recorder`` metadata: the thread
    that packs and writes) over all processes' loop CPU is a direct, less noisy attribution.
    """
    out = []
    keys = dict.fromkeys((r["n"], r["method"]) for r in rows if r["ok"])
    for n, meth in keys:
        runs = [r for r in rows if (r["n"], r["method"]) == (n, meth)]
        pairs = [(a, b) if not a["record"] else (b, a) for a, b in zip(runs[::2], runs[1::2])
                 if a["ok"] and b["ok"] and a["record"] != b["record"]]
        if not pairs:
            continue
        med = statistics.median
        on, off = [p[1] for p in pairs], [p[0] for p in pairs]
        tput = [p[1]["env_steps_per_s"] / p[0]["env_steps_per_s"] for p in pairs]
        cpu = [p[1]["cpu_ms_per_env_step"]["total"] / p[0]["cpu_ms_per_env_step"]["total"] for p in pairs]
        share = [r["record_write_cpu_s"] / r["loop_cpu_s_total"] for r in on
                 if r.get("record_write_cpu_s") is not None and r["loop_cpu_s_total"] > 0]
        out.append({"n": n, "method": meth, "pairs": len(pairs),
                    "throughput_ratio": med(tput), "throughput_ratios": tput, "cost": 1.0 - med(tput),
                    "throughput_ratio_of_medians": med(r["env_steps_per_s"] for r in on)
                    / med(r["env_steps_per_s"] for r in off),
                    "env_steps_per_s_record": med(r["env_steps_per_s"] for r in on),
                    "env_steps_per_s_no_record": med(r["env_steps_per_s"] for r in off),
                    "cpu_ratio": med(cpu), "cpu_ratios": cpu,
                    "recorder_cpu_share": med(share) if share else None})
    return out


def _lockstep_row(n: int, method: str, learner_ms: float, run_step_ms: float) -> dict:
    """The bare lockstep floor at n: without compute, with each agent busy for the learners' measured time, and
    that with the wire contract's real messages encoded and decoded; the run's step time against each."""
    from launch.bench.lockstep_floor import lockstep_floor

    work_us = 1000.0 * learner_ms
    bare, busy = lockstep_floor(n), lockstep_floor(n, work_us=work_us)
    wire = lockstep_floor(n, work_us=work_us, messages=True)
    print(f"        bare lockstep (observations and actions only, no node code): {bare['steps_per_s']:7.1f} steps/s; with "
          f"{work_us:.0f} us busy per agent-step (the learners' measured compute): "
          f"{busy['steps_per_s']:7.1f} steps/s, CPU {busy['cpu_ms_per_step']:.2f} ms/step; that with real messages "
          f"encoded and decoded: {wire['steps_per_s']:7.1f} steps/s, CPU {wire['cpu_ms_per_step']:.2f} ms/step "
          f"(host steal {100 * bare['host_steal_share']:.0f} / {100 * busy['host_steal_share']:.0f} / "
          f"{100 * wire['host_steal_share']:.0f} %)", flush=True)
    ratios = {"run_per_busy_floor": run_step_ms / busy["step_ms"], "run_per_wire_floor": run_step_ms / wire["step_ms"],
              "wire_floor_per_busy_floor": wire["step_ms"] / busy["step_ms"]}
    print(f"        the run's step time: {ratios['run_per_busy_floor']:.2f}x the floor with the learners' compute, "
          f"{ratios['run_per_wire_floor']:.2f}x that with real messages (which is "
          f"{ratios['wire_floor_per_busy_floor']:.2f}x the former)", flush=True)
    return {"n": n, "method": method, "bare": bare, "with_learner_compute": busy,
            "with_learner_compute_and_messages": wire, "run_step_ms": run_step_ms, **ratios}


def _engine_beside(n: int, method: str) -> dict:
    """The sweep engine's CPU per agent-step for the run's scenario and method (one worker, 30 seeds, 5 episodes
    after 3 of warm-up; the same learner step as the nodes')."""
    from launch.bench.sweep_throughput import engine_rate

    e = engine_rate(SCENARIO_OF_N[n], method, seeds=30, episodes=5)
    return e | {"cpu_us_per_agent_step": 1e6 * e["cpu_s"] / e["agent_steps"]}


def run(args: argparse.Namespace) -> int:
    ns = [int(x) for x in args.n.split(",")]
    methods = [x for x in args.methods.split(",") if x]
    for n in ns:
        if n not in SCENARIO_OF_N:
            print(f"kth bench run: n must be one of {sorted(SCENARIO_OF_N)}, got {n}", file=sys.stderr)
            return 2
    for meth in methods:
        if meth not in METHOD_NAMES:
            print(f"kth bench run: unknown method {meth!r}", file=sys.stderr)
            return 2
    from agent_node.kernel import PATH

    print(f"learner step: {PATH}", flush=True)
    print("Zenoh floor (two processes, both clients of a router) ...", flush=True)
    floor = zenoh_floor(args.rounds)
    print(f"  get/reply round trip {floor['get_reply_roundtrip_us']:.0f} us, pub/sub round trip "
          f"{floor['pubsub_roundtrip_us']:.0f} us (two-hop one-way {floor['two_hop_one_way_us']:.0f} us)", flush=True)
    rows = []
    modes = {"both": (False, True), "on": (True,), "off": (False,)}[args.record]
    jobs = [(n, meth, record) for n in ns for meth in methods
            for rep in range(args.repeats if len(modes) > 1 else 1)
            for record in (modes if rep % 2 == 0 else modes[::-1])]  # alternate the order against drift
    lockstep = []
    with tempfile.TemporaryDirectory(prefix="kth-bench-run-") as tmp:
        for n, meth, record in jobs:
            r = bench_one(n, meth, args.episodes, args.seed, Path(tmp), record)
            tag = "rec  " if record else "norec"
            if r["ok"]:
                r["other_per_two_hop_floor"] = r["other_ms_per_step"] * 1000.0 / floor["two_hop_one_way_us"]
                print(f"  n={n:2d} {meth:11s} {tag} {r['env_steps_per_s']:7.1f} env-steps/s  step {r['step_ms']:6.2f} ms"
                      f" = learners {r['learner_ms_per_step']:5.2f} + other {r['other_ms_per_step']:6.2f} ms"
                      f" (learners' CPU {1000.0 * r['learner_ms_per_step_sum'] / n:.0f} us per agent per env-step)"
                      f" ({r['other_per_two_hop_floor']:.1f}x two-hop floor); CPU {r['cpu_ms_per_env_step']['total']:.2f} ms/step;"
                      f" timeouts {r['advice_timeouts']};"
                      f" agent RSS {r['max_agent_rss_mib']:.0f} MiB (learner {r['agent_learner']}, torch"
                      f" {'imported' if r['agent_torch_imported'] else 'not imported'}); host steal {100 * r['host_steal_share']:.0f} %", flush=True)
                if not any(x.get("engine") for x in rows if (x["n"], x["method"]) == (n, meth)):
                    r["engine"] = _engine_beside(n, meth)
                    print(f"        the sweep engine, same scenario and method, 30 seeds in one process: "
                          f"{r['engine']['cpu_us_per_agent_step']:.1f} us CPU per agent-step", flush=True)
                if args.lockstep_floor and not any((x["n"], x["method"]) == (n, meth) for x in lockstep):
                    lockstep.append(_lockstep_row(n, meth, r["learner_ms_per_step_sum"] / n, r["step_ms"]))
            else:
                print(f"  n={n:2d} {meth:11s} {tag} FAILED: {r['error'].strip().splitlines()[-1:]}", flush=True)
            rows.append(r)
    recording = recording_cost(rows) if len(modes) > 1 else []
    if recording:
        print("Recording cost (with / without, adjacent pairs in one invocation):", flush=True)
        for c in recording:
            share = c["recorder_cpu_share"]
            print(f"  n={c['n']:2d} {c['method']:11s} throughput ratio {c['throughput_ratio']:.3f} (median of "
                  f"{c['pairs']} pairs: {', '.join(f'{x:.2f}' for x in c['throughput_ratios'])}); CPU per env step "
                  f"ratio {c['cpu_ratio']:.3f}; the recorders' own CPU "
                  + ("-" if share is None else f"{100 * share:.1f} %") + " of the loop CPU", flush=True)
    result = {"bench": "run", "learner_kernel": PATH, "zenoh_floor": floor, "runs": rows, "recording": recording, "lockstep_floor": lockstep,
              "episodes": args.episodes, "seed": args.seed, "versions": versions(),
              "command": "kth bench run " + " ".join(sys.argv[3:] if sys.argv[1:3] == ["bench", "run"] else [])}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"written {args.json}")
    return 0 if all(r["ok"] for r in rows) else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth bench run``."""
    p = subparsers.add_parser("run", help="lockstep env-steps/s of kth run per n and method, beside a Zenoh floor",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--n", default="3,5,10,15", help="agent counts (scenarios 3a5m, 5a10m, 10a5m, 15a3m)")
    p.add_argument("--methods", default=",".join(METHOD_NAMES))
    p.add_argument("--episodes", type=int, default=20, help="episodes per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=2000, help="round trips of the Zenoh floor")
    p.add_argument("--record", choices=("both", "on", "off"), default="both",
                   help="MCAP recording: both = each run with and without, reported as a ratio")
    p.add_argument("--repeats", type=int, default=1, help="with --record both: pairs of runs per n and method")
    p.add_argument("--no-lockstep-floor", dest="lockstep_floor", action="store_false",
                   help="skip the bare lockstep floor (observations and actions between n+1 processes, no node code)")
    p.add_argument("--json", default=None, metavar="FILE")
    p.set_defaults(func=run)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--echo":
        _echo(sys.argv[2], sys.argv[3])
    else:
        parser = argparse.ArgumentParser(prog="kth bench")
        register(parser.add_subparsers(dest="bench", required=True))
        sys.exit(run(parser.parse_args(["run"] + sys.argv[1:])))
