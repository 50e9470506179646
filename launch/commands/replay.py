"""``kth replay RUN_DIR_OR_FILE``: what a run's MCAP record holds, counted from the record itself.

Counts per kind (what was sent: one ``experience`` per broadcast, one ``advice_query`` per get, one
``advice_reply`` per reply; and the environment and control kinds), what was received
(deliveries), rejected and late; payload bytes by kind, sent and received, and for a run dir the bytes
each process's TCP sockets carried (``sockets/<process>.json``, the kernel's counts: Zenoh's framing,
batching and the environment's traffic included); transfer messages per episode; a timeline of messages and bytes
per second (or per episode). ``--episode K`` re-plays episode K's recorded actions on a fresh MNT
at its recorded layout and checks every recorded step; ``--render FILE.gif|png`` draws it from the
recorded ``env/state`` messages. ``--export-foxglove OUT.mcap`` writes the field per step and the
transfer messages per step by kind as JSON channels with JSON Schemas, for the Foxglove viewer
(launch/record/foxglove.py).

Exit status: 0 when the record is complete; 1 when it is partial (a file missing, cut or unreadable:
what is shown is what the readable files hold, and the output says what is missing); 2 when nothing
can be read (not MCAP, not a kth record, a newer version, no files).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_PARTIAL, EXIT_UNREADABLE = 1, 2


def _fmt(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.items()) or "none"


def _print_text(res: dict, out=None) -> None:
    p = lambda *a: print(*a, file=out or sys.stdout)  # noqa: E731
    state = "complete" if res["complete"] else "PARTIAL"
    p(f"record {res['record']} (run {res['run_id']}): {len(res['files'])} file(s), {state}")
    for f in res["files"]:
        how = "counts from the summary" if f["source"] == "summary" else f["note"]
        p(f"  {f['file']}: {f['node']}, {f['messages']} messages; {how}")
    for name in res["missing"]:
        p(f"  MISSING: {name} is listed in processes.json but has no record file: its messages are not counted")
    for prob in res["problems"]:
        p(f"  PROBLEM: {prob}")
    p("")
    p("sent (tx, one per message as sent):  " + _fmt(res["counts"]))
    p("received (rx, deliveries):           " + _fmt(res["received"]))
    if res["rejected"] or res["late"]:
        p("rejected (rx, dropped at receipt):   " + _fmt(res["rejected"]))
        p("late (rx, reply after its get):      " + _fmt(res["late"]))
    tm = res["transfer_messages"]
    p(f"transfer messages: {_fmt(tm)}; total {res['transfer_messages_total']}; "
      f"deliveries {res['deliveries_total']} ({_fmt(res['deliveries'])})")
    p("payload bytes sent (tx):             " + _fmt(res["bytes"]))
    p("payload bytes received (rx, ok):     " + _fmt(res["bytes_received"]))
    if res.get("socket_bytes"):
        p("TCP bytes by process (kernel TCP_INFO, Zenoh framing and all; sent / received):")
        for name, b in res["socket_bytes"].items():
            p(f"  {name:>12}: {b['sent']} / {b['received']} over {b['connections']} connection(s)")
    if res.get("summary_check"):
        sc = res["summary_check"]
        p("summary.json: " + ("the record's transfer counts (sent and received) equal its counters"
                              if sc["match"] else "MISMATCH with the record: " + json.dumps(sc["kinds"])))
    rows = res["transfer_per_episode"]
    if rows:
        p("")
        p(f"transfer messages per episode ({res['episodes']} episodes; mean "
          + ", ".join(f"{k} {v:.2f}" for k, v in res["transfer_messages_per_episode"].items()) + "):")
        block = max(1, -(-len(rows) // 40))
        p(f"  {'episode' if block == 1 else 'episodes':>11} {'experience':>10} {'query':>7} {'reply':>7} {'total':>7}")
        for i in range(0, len(rows), block):
            chunk = rows[i:i + block]
            label = str(chunk[0]["episode"]) if block == 1 else f"{chunk[0]['episode']}-{chunk[-1]['episode']}"
            s = lambda k: sum(r[k] for r in chunk)  # noqa: E731
            p(f"  {label:>11} {s('experience'):>10} {s('advice_query'):>7} {s('advice_reply'):>7} {s('total'):>7}")
    tl = res["timeline"]
    if tl["rows"]:
        p("")
        if tl["unit"] == "second":
            p(f"timeline (sent messages per {tl['bin_s']:g} s):")
            p(f"  {'t (s)':>7} {'messages':>9} {'bytes':>9} {'transfer':>9} {'tr. bytes':>9}")
            for r in tl["rows"]:
                p(f"  {r['t_s']:>7g} {r['messages']:>9} {r['bytes']:>9} {r['transfer_messages']:>9} {r['transfer_bytes']:>9}")
        else:
            p("timeline (sent messages per episode):")
            p(f"  {'episode':>7} {'messages':>9} {'bytes':>9} {'transfer':>9}")
            for r in tl["rows"]:
                e = "-" if r["episode"] is None else r["episode"]
                p(f"  {e:>7} {r['messages']:>9} {r['bytes']:>9} {r['transfer_messages']:>9}")


def _print_episode(ep: dict, out=None) -> None:
    """The lines about one re-played episode (all that ``--episode K`` prints)."""
    p = lambda *a: print(*a, file=out or sys.stdout)  # noqa: E731
    p(f"episode {ep['episode']}: {ep['steps']} steps, outcomes {', '.join(ep['outcome_names'])}; transfer messages "
      + _fmt({k: v for k, v in ep["transfer_messages"].items() if k != "episode"}))
    p("  re-played on a fresh MNT at the recorded layout with the recorded actions: "
      + ("every step equals the recorded state" if ep["match"] else "DIFFERS: " + "; ".join(ep["mismatches"][:5])))
    if ep.get("render"):
        p(f"  drawn to {ep['render']} ({ep['frames']} frames)")


def main(args: argparse.Namespace) -> int:
    from launch.record import analysis as replay
    from protocol.recording import RecordError, open_record

    if args.render is not None and args.episode is None:
        print("kth replay: error: --render needs --episode K (the episode to draw)", file=sys.stderr)
        return EXIT_UNREADABLE
    path = Path(args.path)
    try:
        rec = open_record(path)
    except RecordError as exc:
        print(f"kth replay: error: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    if args.export_foxglove is not None:
        return _export(rec, args.export_foxglove, args.episode, code=0 if rec.complete else EXIT_PARTIAL)
    res = replay.analyse(rec, args.timeline, args.bin)
    if path.is_dir():  # a run dir: set the record beside the launcher's counters and the sockets' byte counts
        from protocol.socket_bytes import read_tcp_bytes

        run_dir = path.parent if path.name == "record" else path
        check = replay.compare_summary(res, run_dir)
        if check is not None:
            res["summary_check"] = check
        res["socket_bytes"] = read_tcp_bytes(run_dir)
    code = 0 if rec.complete else EXIT_PARTIAL
    if args.episode is not None:
        from env_server.mnt_core import OUTCOME_NAMES

        try:
            ep = replay.load_episode(rec, args.episode)
            drive = replay.redrive(ep)
            info = {**drive, "outcome_names": [OUTCOME_NAMES[o] for o in drive["recorded_outcomes"]],
                    "transfer_messages": (res["transfer_per_episode"][args.episode]
                                          if args.episode < len(res["transfer_per_episode"]) else {})}
            if args.render:
                info["frames"] = replay.render(ep, args.render)
                info["render"] = str(args.render)
        except (RecordError, ValueError) as exc:
            print(f"kth replay: error: {exc}", file=sys.stderr)
            return EXIT_UNREADABLE
        res["episode"] = info
        if not drive["match"]:
            code = max(code, EXIT_PARTIAL)
    if args.json:
        text = json.dumps(res, indent=2) + "\n"
        if args.json == "-":
            sys.stdout.write(text)
        else:
            Path(args.json).write_text(text)
            _print_text(res)
            print(f"written {args.json}")
    elif "episode" in res:
        _print_episode(res["episode"])
    else:
        _print_text(res)
    if not rec.complete:
        print("kth replay: the record is partial (see above); counts are those of the readable files, up to any cut",
              file=sys.stderr)
    return code


def _export(rec, out: Path, episode: int | None, code: int) -> int:
    """``--export-foxglove``: write the file and say what it holds (and where to look in Foxglove)."""
    from launch.record import foxglove
    from protocol.recording import RecordError

    try:
        w = foxglove.export(rec, out, episode)
    except (RecordError, OSError) as exc:
        print(f"kth replay: error: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    eps = w["episodes"]
    span = f"episode {eps[0]}" if len(eps) == 1 else f"episodes {eps[0]}..{eps[-1]}"
    print(f"written {out}: {w['scene_updates']} steps of {span}; open it in Foxglove: a 3D panel on "
          f"{foxglove.SCENE_TOPIC} (frame {foxglove.FRAME}), a Plot panel on {foxglove.MESSAGES_TOPIC}.experience, "
          f".advice_query, .advice_reply")
    if code:
        print("kth replay: the record is partial; the export holds what the readable files hold", file=sys.stderr)
    return code


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kth replay``."""
    p = subparsers.add_parser(
        "replay", help="read a run's MCAP record: counts per kind, per episode, a timeline; draw an episode",
        description=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", metavar="RUN_DIR_OR_FILE", help="a kth run directory (its record/*.mcap) or one .mcap file")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                   help="write the results as JSON to FILE (to stdout without FILE)")
    p.add_argument("--timeline", choices=("second", "episode"), default="second", help="timeline unit")
    p.add_argument("--bin", type=float, default=None, metavar="SECONDS",
                   help="timeline bin width (default 1 s, wider for runs over a minute)")
    p.add_argument("--episode", type=int, default=None, metavar="K", help="re-play and check episode K")
    p.add_argument("--render", type=Path, default=None, metavar="FILE.gif|png",
                   help="draw episode K from the recorded env/state messages")
    p.add_argument("--export-foxglove", type=Path, default=None, metavar="OUT.mcap",
                   help="write the field per step (foxglove.SceneUpdate on /mnt/scene) and the transfer messages per "
                        "step by kind (/kth/messages) as JSON channels with JSON Schemas, for Foxglove; every "
                        "episode, or episode K with --episode K")
    p.set_defaults(func=main)
