"""The study's results: ``scale.json`` (every point, every slope), ``scale.md`` (tables) and ``scale.png``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from launch.scale.fit import form_slope, predicted, slope_ci

#: The quantities fitted against n, and their labels.
QUANTITIES = {"sent_experience": "experience sent", "sent_advice_query": "queries sent",
              "sent_advice_reply": "replies sent", "sent_total": "transfer messages sent",
              "delivered_total": "transfer deliveries", "transfer_bytes": "transfer payload bytes",
              "tcp_bytes": "TCP bytes, every socket"}
ENGINE_QUANTITIES = ("sent_experience", "sent_advice_query", "sent_advice_reply", "sent_total", "delivered_total")


def _by_seed(rows: list[dict], quantity: str, keep: set[tuple[int, int]] | None = None) -> dict[int, dict[int, float]]:
    """``{seed: {n: per-episode quantity}}`` of ``rows`` (only the (seed, n) points in ``keep``, if given)."""
    out: dict[int, dict[int, float]] = {}
    for r in rows:
        v = r["per_episode"].get(quantity)
        if v is not None and (keep is None or (r["seed"], r["n"]) in keep):
            out.setdefault(r["seed"], {})[r["n"]] = v
    return out


def fits(real: list[dict], engine: list[dict], study, phase_at) -> list[dict]:
    """A slope row per (method, stage, quantity): real runs, engine over the n of the real runs (the same slope
    where their counts agree), engine over all n; ``phase_at(method, k)``: the method's phase at episode k."""
    from agent_node.methods import spec_of

    out = []
    for method in study.methods:
        for stage, k in study.starts.items():
            pick = lambda rows: [r for r in rows if r["method"] == method and r["k"] == k]  # noqa: E731
            rr, er = pick(real), pick(engine)
            sends = spec_of(method).sends()
            for q in QUANTITIES:
                if q.startswith("sent_") and q != "sent_total" and q.removeprefix("sent_") not in sends:
                    continue  # a kind the method never sends
                pred, src = predicted(q, method, phase_at(method, k))
                real_ns = sorted({r["n"] for r in rr if r["per_episode"].get(q)})
                row = {"method": method, "stage": stage, "k": k, "quantity": q, "real": slope_ci(_by_seed(rr, q)),
                       "predicted": pred, "form_over_n": form_slope(pred, real_ns), "from": src}
                if q in ENGINE_QUANTITIES:
                    row["engine"] = slope_ci(_by_seed(er, q, {(r["seed"], r["n"]) for r in rr}))
                    row["engine_all_n"] = slope_ci(_by_seed(er, q))
                out.append(row)
    return out


def _ci(f: dict | None) -> str:
    if not f or f["mean"] is None:
        return "-"
    text = f"{f['mean']:.2f}"
    if f["ci95"]:
        text += f" [{f['ci95'][0]:.2f}, {f['ci95'][1]:.2f}]"
    return text + f" ({f['seeds']})"


def _mean(rows: list[dict], q: str) -> float | None:
    vals = [r["per_episode"].get(q) for r in rows if r["per_episode"].get(q) is not None]
    return float(np.mean(vals)) if vals else None


def _f(x, nd=1) -> str:
    return "-" if x is None else f"{x:,.{nd}f}"


def markdown(res: dict) -> str:
    """The tables of ``scale.md``."""
    study, real = res["study"], res["real"]
    lines = ["# Transfer messages and bytes against the number of agents, at three stages of training", "",
             f"Command: `{res['command']}`", "", "## What ran", ""]
    lines += [f"* {line}" for line in res["status"]] + [""]
    lines += ["## Fitted log-log slopes against n", "",
              "Per episode of the window, one least-squares slope per seed, mean and 95 % t-interval over the seeds "
              "(seeds with a slope in parentheses). *real*: `kth run` processes over Zenoh, counted from the MCAP "
              "records and the kernel's TCP counters; *engine*: counted by the sweep engine over the same windows "
              "from the same state, over the real runs' points (seed and n: the same slope wherever the counts "
              "agree) and over every n it counted.", "",
              "*paper over these n*: the slope the paper's form (n, or n (n - 1)) has over the n of the real runs "
              "(a power law fitted to n (n - 1) has a slope above 2 at small n).", "",
              "| method | stage | quantity | real | engine (same n) | engine (all n) | paper | paper over these n "
              "| from |",
              "|---|---|---|---|---|---|---|---|---|"]
    for f in res["fits"]:
        if f["real"]["mean"] is None and (not f.get("engine_all_n") or f["engine_all_n"]["mean"] is None):
            continue
        pred = "-" if f["predicted"] is None else f"{f['predicted']:g}"
        form = "-" if f["form_over_n"] is None else f"{f['form_over_n']:.2f}"
        lines.append(f"| {f['method']} | {f['stage']} % | {QUANTITIES[f['quantity']]} | {_ci(f['real'])} | "
                     f"{_ci(f.get('engine'))} | {_ci(f.get('engine_all_n'))} | {pred} | {form} | {f['from']} |")
    lines += ["", "## Every point (real runs; means over seeds)", "",
              "Per episode. *per target*: per agent-episode that reached the target (the cost of a success). "
              "*TCP / payload*: the bytes every process's sockets sent over the payload bytes every process received "
              "(Zenoh's framing and batching, and the sender-to-router leg of each broadcast and query, which the "
              "router then forwards: received once per receiver). *= engine*: every run's counts equal the engine's for its seed.", "",
              "| method | stage | n | seeds | success | experience | queries | replies | deliveries | transfer B "
              "| TCP B | TCP / payload | messages / target | TCP B / target | = engine |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["method"], r["stage"], r["n"]) for r in real},
                  key=lambda t: (study["methods"].index(t[0]), t[1], t[2]))
    for method, stage, n in keys:
        rs = [r for r in real if (r["method"], r["stage"], r["n"]) == (method, stage, n)]
        pe = lambda q: _mean(rs, q)  # noqa: E731
        targets = pe("targets")
        per_target = lambda q: None if not targets or pe(q) is None else pe(q) / targets  # noqa: E731
        ratio = (None if not pe("payload_bytes_received") or pe("tcp_bytes") is None
                 else pe("tcp_bytes") / pe("payload_bytes_received"))
        same = all(r.get("equals_engine") for r in rs) if all("equals_engine" in r for r in rs) else None
        lines.append(f"| {method} | {stage} % | {n} | {len(rs)} | {np.mean([r['success_rate'] for r in rs]):.3f} | "
                     f"{_f(pe('sent_experience'))} | {_f(pe('sent_advice_query'))} | {_f(pe('sent_advice_reply'))} | "
                     f"{_f(pe('delivered_total'))} | {_f(pe('transfer_bytes'), 0)} | {_f(pe('tcp_bytes'), 0)} | "
                     f"{_f(ratio, 2)} | {_f(per_target('sent_total'))} | {_f(per_target('tcp_bytes'), 0)} | "
                     f"{'-' if same is None else 'yes' if same else 'NO'} |")
    return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
    """Rows: messages sent, deliveries, TCP bytes (per episode); columns: the stages; log-log against n.
    Markers: real runs (mean, bars min..max over seeds); dashed: counted by the engine."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    study, real, engine = res["study"], res["real"], res["engine"]
    stages = list(study["stages"])
    rows = (("sent_total", "transfer messages sent / episode"), ("delivered_total", "deliveries / episode"),
            ("tcp_bytes", "TCP bytes (all sockets) / episode"))
    fig, axes = plt.subplots(len(rows), len(stages), figsize=(4.2 * len(stages), 3.4 * len(rows)), squeeze=False)
    colors = dict(zip(study["methods"], plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    plain = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
    for i, (q, label) in enumerate(rows):
        for j, stage in enumerate(stages):
            ax = axes[i][j]
            for method in study["methods"]:
                c = colors[method]
                for src, style in ((real, "o"), (engine, "--")):
                    pts = {}
                    for r in src:
                        v = r["per_episode"].get(q)
                        if r["method"] == method and r["stage"] == stage and v:
                            pts.setdefault(r["n"], []).append(v)
                    if not pts:
                        continue
                    ns = sorted(pts)
                    mean = [float(np.mean(pts[n])) for n in ns]
                    if style == "o":
                        err = [[m - min(pts[n]) for n, m in zip(ns, mean)], [max(pts[n]) - m for n, m in zip(ns, mean)]]
                        ax.errorbar(ns, mean, yerr=err, fmt="o", color=c, ms=4, capsize=2, label=method)
                    else:
                        ax.plot(ns, mean, "--", color=c, lw=1, alpha=0.8,
                                label=None if any(r["method"] == method and r["stage"] == stage for r in real)
                                else f"{method} (engine)")
            panel = [(r["n"], r["per_episode"][q]) for r in real + engine
                     if r["stage"] == stage and r["per_episode"].get(q)]
            ns_here = sorted({n for n, _ in panel})
            if len(ns_here) >= 2:  # guides through the median point at the smallest n
                x = np.array([ns_here[0], ns_here[-1]], dtype=float)
                y0 = float(np.median([v for n, v in panel if n == ns_here[0]]))
                for p, ls in ((1, ":"), (2, "-.")):
                    ax.plot(x, y0 * (x / x[0]) ** p, ls, color="gray", lw=0.8, label="∝ n" if p == 1 else "∝ n²")
            ax.set_xscale("log")
            ax.set_yscale("log")
            if ns_here:
                ax.set_xticks([n for n in (2, 3, 5, 10, 20, 50, 100) if ns_here[0] <= n <= ns_here[-1]])
            ax.xaxis.set_major_formatter(plain)
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.grid(True, which="both", alpha=0.25)
            if i == 0:
                ax.set_title(f"stage {stage} % (episodes {study['starts'][str(stage)]}.."
                             f"{study['starts'][str(stage)] + study['episodes'] - 1})")
            if j == 0:
                ax.set_ylabel(label)
            if i == len(rows) - 1:
                ax.set_xlabel("agents n")
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.suptitle("markers: kth run over Zenoh (record and kernel TCP counters; bars: min..max over seeds); "
                 "dashed: counted by the engine", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def engine_equals_real(real: list[dict], engine: list[dict]) -> None:
    """Mark each real row ``equals_engine``: its message counts equal the engine's for its seed and window."""
    index = {(e["method"], e["n"], e["k"], e["seed"]): e for e in engine}
    for r in real:
        e = index.get((r["method"], r["n"], r["k"], r["seed"]))
        if e is not None:
            r["equals_engine"] = all(math.isclose(r["per_episode"][q], e["per_episode"][q]) for q in ENGINE_QUANTITIES)
