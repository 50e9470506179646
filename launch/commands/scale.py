"""``kth scale``: transfer messages against the number of agents, counted from real runs' MCAP records.

For each method and n it makes a real ``kth run`` (one process per learner, Zenoh, recording on)
of the paper's scenario with n agents — 3a5m, 5a10m, 10a5m, 15a3m: the scenarios fix the mine
count with n, and n cannot be overridden on its own (``scenario_config`` overrides size, mines,
steps, sonar and rewards, not the agent count) — then reads the counts back from the run's
record (``protocol/recording.py``), not from the launcher's counters (it checks that the two
agree). It writes ``scale.json``, a Markdown table ``scale.md`` and a log-log plot ``scale.png``
of transfer messages per episode against n, with the slopes fitted per method beside the paper's
predictions.

The paper (Eq. 16-19) counts per step: experience sharing costs n broadcasts (Eq. 17: linear),
action advising adds ``p_ask * n * p_ans * (n - 1)`` answers (Eq. 18: quadratic). Here a query is
one message whatever the number of advisors (one Zenoh get), so advice queries are predicted
linear and replies quadratic; every broadcast and query is delivered to n - 1 agents, so
deliveries are predicted quadratic for both families.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENARIO_OF_N = {3: "3a5m", 5: "5a10m", 10: "10a5m", 15: "15a3m"}
KINDS = ("experience", "advice_query", "advice_reply")
_ROOT = Path(__file__).resolve().parent.parent
#: Paper's predicted log-log slope (messages against n) per kind, and of the total per method family.
PREDICTED_KIND = {"experience": 1.0, "advice_query": 1.0, "advice_reply": 2.0}
PREDICTED_TOTAL = {"idqn": None, "metl-es": 1.0, "etl": 2.0, "adhoc-td": 2.0, "adhoc-visit": 2.0, "kt-hybrid": 2.0}
PREDICTED_DELIVERIES = 2.0
_EQ = {"metl-es": "Eq. 17 (n broadcasts per step)", "etl": "Eq. 18 (p_ask n p_ans (n-1) replies)",
       "adhoc-td": "Eq. 18", "adhoc-visit": "Eq. 18", "kt-hybrid": "Eq. 19 (linear before E, quadratic after)",
       "idqn": "no transfer"}


def run_dir(out: Path, n: int, method: str) -> Path:
    return out / "runs" / f"{SCENARIO_OF_N[n]}-{method}"


def _recorded(d: Path, want: dict) -> bool:
    """``d`` holds a finished run of this configuration with a complete record."""
    from protocol.recording import RecordError, open_record

    try:
        cfg = json.loads((d / "summary.json").read_text())["config"]
    except (OSError, ValueError, KeyError):
        return False
    if any(cfg.get(k) != v for k, v in want.items()):
        return False
    try:
        return open_record(d).complete
    except RecordError:
        return False


def make_run(out: Path, n: int, method: str, episodes: int, seed: int, switch: int | None, reuse: bool) -> dict:
    """One real ``kth run`` (or the one already in its directory, with ``reuse``)."""
    d = run_dir(out, n, method)
    want = {"scenario": SCENARIO_OF_N[n], "method": method, "episodes": episodes, "seed": seed}
    if switch is not None and method == "kt-hybrid":
        want["switch_episode"] = switch
    if reuse and _recorded(d, want):
        return {"ok": True, "reused": True}
    cmd = [sys.executable, "-m", "launch.run", "--scenario", SCENARIO_OF_N[n], "--method", method, "--episodes",
           str(episodes), "--seed", str(seed), "--out", str(d), "--force", "--no-progress"]
    if switch is not None and method == "kt-hybrid":
        cmd += ["--switch-episode", str(switch)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=str(_ROOT), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"ok": False, "error": proc.stderr.strip()[-2000:], "wall_s": wall}
    return {"ok": True, "reused": False, "wall_s": wall}


def measure(out: Path, n: int, method: str) -> dict:
    """Counts of one run read back from its MCAP record, per episode and per env step."""
    from launch.record.analysis import mnt_config
    from protocol.recording import RX, TX, open_record

    d = run_dir(out, n, method)
    rec = open_record(d)
    env = next(f for f in rec.files if f.node == "env_server")
    episodes = int(env.config["episodes"])
    sent, got = rec.counts(TX), rec.counts(RX)
    env_steps = sent.get("state", 0) - episodes  # one state per step, plus each episode's first
    agent_steps = rec.counts(RX, node="env_server").get("act", 0)  # one accepted action per active agent and step
    row = {"n": n, "method": method, "scenario": SCENARIO_OF_N[n], "n_mines": mnt_config(rec).n_mines,
           "episodes": episodes, "env_steps": env_steps, "agent_steps": agent_steps,
           "record_complete": rec.complete,
           "sent": {k: sent.get(k, 0) for k in KINDS}, "received": {k: got.get(k, 0) for k in KINDS}}
    row["total"] = sum(row["sent"].values())
    row["deliveries"] = sum(row["received"].values())
    row["per_episode"] = {k: v / episodes for k, v in row["sent"].items()} | {
        "total": row["total"] / episodes, "deliveries": row["deliveries"] / episodes}
    row["per_env_step"] = {k: v / max(env_steps, 1) for k, v in row["sent"].items()} | {
        "total": row["total"] / max(env_steps, 1), "deliveries": row["deliveries"] / max(env_steps, 1)}
    # per step with all n agents acting (per agent step, times n): the paper's per-step load, free of how long
    # episodes last and how many agents are still on the field (mines and collisions end agents early)
    full = n / max(agent_steps, 1)
    row["per_full_step"] = {k: v * full for k, v in row["sent"].items()} | {
        "total": row["total"] * full, "deliveries": row["deliveries"] * full}
    try:
        s = json.loads((d / "summary.json").read_text())
        row["matches_summary"] = (s["transfer_messages"] == row["sent"] and s["received_messages"] == row["received"])
        row["success_rate"] = s["success_rate"]
        row["env_steps_per_s"] = s["env_steps_per_s"]
    except (OSError, ValueError, KeyError):
        row["matches_summary"] = None
    return row


def slope(ns: list[int], ys: list[float]) -> float | None:
    """Least-squares slope of log y against log n over the points with y > 0 (None with fewer than two)."""
    pts = [(math.log(n), math.log(y)) for n, y in zip(ns, ys) if y > 0]
    if len(pts) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def fit(rows: list[dict]) -> dict:
    """Per method: fitted slopes per kind, of the total and of deliveries, per episode and per env step."""
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        rs = sorted((r for r in rows if r["method"] == method), key=lambda r: r["n"])
        ns = [r["n"] for r in rs]
        out[method] = {unit: {k: slope(ns, [r[unit][k] for r in rs]) for k in (*KINDS, "total", "deliveries")}
                       for unit in ("per_episode", "per_env_step", "per_full_step")}
    return out


def _f(x, nd=2) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(rows: list[dict], slopes: dict, command: str) -> str:
    lines = ["# Transfer messages against the number of agents", "",
             f"Command: `{command}`", "",
             "Counts read back from each run's MCAP record (`kth replay` counts); `=summary` says whether they "
             "equal the launcher's counters in `summary.json` (sent and received, kind by kind).", "",
             "Per full step = per agent step times n: the paper's per-step load with all n agents acting "
             "(episodes end early and agents leave the field at different rates for different n).", "",
             "| method | n | scenario | episodes | env steps / ep | agent steps / ep | experience / ep | query / ep "
             "| reply / ep | total / ep | deliveries / ep | total / full step | =summary |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["method"], r["n"])):
        pe = r["per_episode"]
        lines.append(f"| {r['method']} | {r['n']} | {r['scenario']} | {r['episodes']} | "
                     f"{r['env_steps'] / r['episodes']:.1f} | {r['agent_steps'] / r['episodes']:.1f} | "
                     f"{pe['experience']:.1f} | {pe['advice_query']:.1f} | "
                     f"{pe['advice_reply']:.1f} | {pe['total']:.1f} | {pe['deliveries']:.1f} | "
                     f"{r['per_full_step']['total']:.2f} | {'yes' if r['matches_summary'] else 'NO'} |")
    lines += ["", "Fitted log-log slopes (least squares over n; '-' where a count is 0) beside the paper's "
              "prediction (Eq. 16-19):", "",
              "| method | quantity | slope per episode | per env step | per full step | predicted | from |",
              "|---|---|---|---|---|---|---|"]
    for method, s in slopes.items():
        for k in (*KINDS, "total", "deliveries"):
            pe, ps, pf = s["per_episode"][k], s["per_env_step"][k], s["per_full_step"][k]
            if pe is None and ps is None and pf is None:
                continue
            pred = (PREDICTED_KIND.get(k) if k in KINDS else PREDICTED_TOTAL.get(method) if k == "total"
                    else PREDICTED_DELIVERIES)
            src = _EQ.get(method, "") if k == "total" else ("n - 1 receivers per broadcast or query"
                                                            if k == "deliveries" else "one message per " + {
                                                                "experience": "broadcast", "advice_query": "get",
                                                                "advice_reply": "answer"}[k])
            lines.append(f"| {method} | {k} | {_f(pe)} | {_f(ps)} | {_f(pf)} | {_f(pred, 0)} | {src} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], slopes: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    methods = list(slopes)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, unit, title in ((axes[0], "per_episode", "transfer messages per episode"),
                            (axes[1], "per_full_step", "per step with all n agents acting")):
        key = "total"
        for c, method in zip(colors, methods):
            rs = sorted((r for r in rows if r["method"] == method), key=lambda r: r["n"])
            ns = [r["n"] for r in rs]
            ys = [r[unit][key] or math.nan for r in rs]  # a zero count has no place on a log axis
            s = slopes[method][unit][key]
            ax.plot(ns, ys, "o-", color=c, label=f"{method} (slope {_f(s)})")
            if key == "total":
                for k, mk in zip(KINDS, ("^", "s", "v")):
                    yk = [r[unit][k] or math.nan for r in rs]
                    if sum(1 for v in yk if v > 0) > 1 and yk != ys:
                        ax.plot(ns, yk, mk + ":", color=c, alpha=0.6, ms=4, label=f"  {method} {k}")
        ref = [y for r in rows for y in [r[unit][key]] if y > 0]
        if ref:
            n0, y0 = min(r["n"] for r in rows), float(np.median(ref))
            xs = np.array([n0, max(r["n"] for r in rows)])
            for p, ls in ((1, "--"), (2, "-.")):
                ax.plot(xs, y0 * (xs / n0) ** p, ls, color="gray", lw=1, label=f"slope {p}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(sorted({r["n"] for r in rows}))
        plain = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
        ax.xaxis.set_major_formatter(plain)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("agents n")
        ax.set_title(title)
        ax.set_ylabel("transfer messages (all kinds; dotted: by kind)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("kth run, counted from the MCAP records")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    from agent_node.methods import METHOD_NAMES

    try:
        ns = [int(x) for x in str(args.n).split(",") if x]
    except ValueError:
        print(f"kth scale: error: --n must be a comma-separated list of integers, got {args.n!r}", file=sys.stderr)
        return 2
    methods = [x for x in args.method.split(",") if x]
    bad = [n for n in ns if n not in SCENARIO_OF_N]
    if bad or not ns:
        print(f"kth scale: error: n must be among {sorted(SCENARIO_OF_N)} (scenarios "
              f"{', '.join(SCENARIO_OF_N.values())}), got {bad or args.n}", file=sys.stderr)
        return 2
    unknown = [x for x in methods if x not in METHOD_NAMES]
    if unknown or not methods:
        print(f"kth scale: error: unknown method(s) {', '.join(unknown) or '(none)'}; known: {', '.join(METHOD_NAMES)}",
              file=sys.stderr)
        return 2
    if args.episodes < 1:
        print("kth scale: error: --episodes must be >= 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"kth scale: error: --out {out} is not a directory", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    command = "kth scale " + " ".join(
        [f"--method {','.join(methods)}", f"--n {','.join(map(str, ns))}", f"--episodes {args.episodes}",
         f"--seed {args.seed}"] + ([f"--switch-episode {args.switch_episode}"] if args.switch_episode is not None else [])
        + [f"--out {args.out}"])
    rows, failed = [], []
    for method in methods:
        for n in ns:
            print(f"kth scale: {method} n={n} ({SCENARIO_OF_N[n]}, {args.episodes} episodes) ...", file=sys.stderr,
                  flush=True)
            r = make_run(out, n, method, args.episodes, args.seed, args.switch_episode, reuse=not args.force)
            if not r["ok"]:
                print(f"kth scale: {method} n={n} FAILED:\n{r['error']}", file=sys.stderr)
                failed.append((method, n))
                continue
            row = measure(out, n, method) | {"wall_s": r.get("wall_s"), "reused": r["reused"]}
            rows.append(row)
            pe = row["per_episode"]
            print(f"  {'(reused) ' if r['reused'] else ''}per episode: " + ", ".join(f"{k} {pe[k]:.1f}" for k in KINDS)
                  + f"; total {pe['total']:.1f}, deliveries {pe['deliveries']:.1f}; record = summary: "
                  f"{row['matches_summary']}", file=sys.stderr, flush=True)
    if not rows:
        return 1
    slopes = fit(rows)
    (out / "scale.json").write_text(json.dumps({"command": command, "rows": rows, "slopes": slopes,
                                                "predicted": {"kind": PREDICTED_KIND, "total": PREDICTED_TOTAL,
                                                              "deliveries": PREDICTED_DELIVERIES}}, indent=2) + "\n")
    md = markdown(rows, slopes, command)
    (out / "scale.md").write_text(md)
    plot(rows, slopes, out / "scale.png")
    print(md)
    print(f"written {out / 'scale.md'}, {out / 'scale.json'}, {out / 'scale.png'}", file=sys.stderr)
    mismatch = [(r["method"], r["n"]) for r in rows if r["matches_summary"] is False or not r["record_complete"]]
    if mismatch:
        print(f"kth scale: the record and summary.json disagree (or a record is partial) for {mismatch}", file=sys.stderr)
    return 1 if failed or mismatch else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth scale``."""
    p = subparsers.add_parser(
        "scale", help="transfer messages vs the number of agents, counted from real runs' MCAP records",
        description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", required=True, help="method(s), comma-separated (e.g. metl-es,etl)")
    p.add_argument("--n", default="3,5,10,15", help="agent counts among 3,5,10,15 (scenarios 3a5m, 5a10m, 10a5m, 15a3m)")
    p.add_argument("--episodes", type=int, required=True, help="episodes per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--switch-episode", type=int, default=None, help="KT-Hybrid's E (default 10%% of the episodes)")
    p.add_argument("--out", type=Path, required=True, help="directory: runs/<scenario>-<method>/, scale.{md,json,png}")
    p.add_argument("--force", action="store_true",
                   help="re-run runs whose directory already holds this configuration's run with a complete record")
    p.set_defaults(func=main)
