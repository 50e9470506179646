"""MCAP recording and its reader: a real ``kth run``'s record agrees with its counters; bad records fail clearly.

The run test records a short kt-hybrid run across its switch, with garbage injected on the wire,
and checks that the counts read back from the four files equal ``summary.json`` kind by kind
(sent: one ``experience`` per broadcast, one ``advice_query`` per get, one ``advice_reply`` per
reply; received: the deliveries), the nodes' own per-type counters and ``episodes.npz`` per
episode; that a recorded episode re-played on a fresh MNT reproduces its recorded outcomes. The
other tests write files directly: a killed writer (a real SIGKILL and a cut file), not MCAP, a
newer version, a run dir with a file missing.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from protocol import messages as m
from protocol.recording import (LATE, MAGIC, REJECTED, RX, TX, Recorder, RecordError, open_record, read_file)
from test_runtime import connect, free_port

ROOT = Path(__file__).resolve().parent.parent
TRANSFER = ("experience", "advice_query", "advice_reply")


def _replay(capsys, *argv) -> tuple[int, str, str]:
    from launch.cli import main

    code = main(["replay", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


def _write(path: Path, n: int = 50, **kw) -> Recorder:
    rec = Recorder(path, "agent_0", "unit", {"scenario": "3a5m", "episodes": 2, "out": Path("/x")},
                   {"n_agents": 3}, **kw)
    for i in range(n):
        rec.tx("kth/unit/exp/agent_0", "exp", m.encode(m.Action(0, i, 0, i % 5)))
        rec.rx("kth/unit/env/obs/agent_0", "obs", b"obs%d" % i)
    return rec


# ------------------------------------------------------------------------------ unit
def test_recorder_round_trip(tmp_path):
    path = tmp_path / "agent_0.mcap"
    rec = _write(path, 40)
    rec.rx("kth/unit/exp/agent_1", "exp", b"\xc1 garbage", REJECTED)
    rec.rx("kth/unit/advice/agent_2", "reply", b"late", LATE)
    threads = [threading.Thread(target=lambda: [rec.rx("kth/unit/ctl/step/agent_1", "step", b"s") for _ in range(100)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()

    f = read_file(path)
    assert f.source == "summary" and f.complete and f.node == "agent_0" and f.run_id == "unit"
    assert f.config == {"scenario": "3a5m", "episodes": 2, "out": "/x"}
    assert f.field == {"n_agents": 3}
    assert f.metadata["kth.versions"]["mcap"]
    by = {(c.topic, c.direction, c.type, c.status): c.messages for c in f.channels.values()}
    assert by == {("kth/unit/exp/agent_0", TX, "exp", "ok"): 40, ("kth/unit/env/obs/agent_0", RX, "obs", "ok"): 40,
                  ("kth/unit/exp/agent_1", RX, "exp", REJECTED): 1, ("kth/unit/advice/agent_2", RX, "reply", LATE): 1,
                  ("kth/unit/ctl/step/agent_1", RX, "step", "ok"): 400}
    for c in f.channels.values():
        assert c.node == "agent_0"
    r = open_record(path)
    assert r.counts() == {"experience": 40}
    assert r.counts(RX) == {"obs": 40, "step": 400}
    assert r.counts(RX, REJECTED) == {"experience": 1} and r.counts(RX, LATE) == {"advice_reply": 1}
    msgs = list(r.messages(types=["exp"], direction=TX))
    assert [m.decode(x.data, m.Context(3, 28, 5, 16), m.Action).step for x in msgs] == list(range(40))
    assert [x.sequence for x in msgs] == list(range(1, 41))
    assert all(x.publish_time == x.log_time > 0 for x in msgs)
    assert [x.log_time for x in msgs] == sorted(x.log_time for x in msgs)


def test_a_cut_file_is_read_up_to_the_cut_by_a_stream_scan(tmp_path):
    path = tmp_path / "agent_0.mcap"
    rec = _write(path, 200, flush_interval=10.0)
    rec.flush()  # the first 200 pairs are on disk in whole chunks
    on_disk = path.stat().st_size
    for i in range(100):
        rec.tx("kth/unit/env/act/agent_0", "act", b"a")
    rec.close()
    cut = tmp_path / "cut" / "agent_0.mcap"
    cut.parent.mkdir()
    cut.write_bytes(path.read_bytes()[: on_disk + 40])  # into the next chunk: a writer killed while writing it
    f = read_file(cut)
    assert f.source == "scan" and not f.complete
    assert "cut" in f.note and "killed" in f.note
    assert f.messages == 400  # every message of the whole chunks, none of the cut one
    r = open_record(cut.parent)
    assert not r.complete and r.counts() == {"experience": 200}
    assert sum(1 for _ in r.messages()) == 400


def test_a_file_without_its_summary_is_whole_when_its_data_end_is_there(tmp_path):
    path = tmp_path / "a.mcap"
    _write(path, 30).close()
    data = path.read_bytes()
    (tmp_path / "b.mcap").write_bytes(data[:-30])  # the footer and the end of the summary gone
    f = read_file(tmp_path / "b.mcap")
    assert f.source == "scan" and f.complete and f.messages == 60


_KILLED_WRITER = r"""
import sys, time
from protocol.recording import Recorder
rec = Recorder(sys.argv[1], "agent_0", "kill", {}, {}, flush_interval=0.5)
i = 0
while True:
    i += 1
    rec.tx("kth/kill/exp/agent_0", "exp", str(time.time_ns()).encode())
    if i == 200:
        print("writing", flush=True)
    time.sleep(0.002)
"""


def test_a_killed_writer_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "agent_0.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    try:
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(2.0)
        killed_at = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    f = read_file(path)
    assert f.source == "scan" and not f.complete
    last = max(int(x.data) for x in open_record(path).messages())
    lost_s = (killed_at - last) / 1e9
    assert f.messages >= 200 and 0 <= lost_s <= 1.0, (f.messages, lost_s)


def test_not_mcap_newer_version_and_foreign_mcap_are_clear_errors(tmp_path, capsys):
    from mcap.writer import Writer

    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"PK\x03\x04 a zip file, not a record" * 4)
    with pytest.raises(RecordError, match="not an MCAP file"):
        read_file(bad)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(RecordError, match="not an MCAP file"):
        read_file(tmp_path / "empty.mcap")
    (tmp_path / "head.mcap").write_bytes(MAGIC + b"\x01\x02")
    with pytest.raises(RecordError, match="cut before its header"):
        read_file(tmp_path / "head.mcap")

    def mcap_with(path: Path, meta: dict | None, profile: str = "kth"):
        buf = io.BytesIO()
        w = Writer(buf)
        w.start(profile=profile)
        if meta is not None:
            w.add_metadata("kth.record", meta)
        c = w.register_channel("kth/x/exp/agent_0", "msgpack", 0, {"direction": "tx", "node": "agent_0"})
        w.add_message(c, 1, b"x", 1)
        w.finish()
        path.write_bytes(buf.getvalue())

    mcap_with(tmp_path / "newer.mcap", {"record_version": "99", "schema_version": "1", "node": "agent_0"})
    with pytest.raises(RecordError, match="newer kth .record version 99"):
        read_file(tmp_path / "newer.mcap")
    mcap_with(tmp_path / "wire.mcap", {"record_version": "1", "schema_version": "7", "node": "agent_0"})
    with pytest.raises(RecordError, match="wire schema version 7"):
        read_file(tmp_path / "wire.mcap")
    mcap_with(tmp_path / "ros.mcap", None, profile="ros2")
    with pytest.raises(RecordError, match="not a kth record"):
        read_file(tmp_path / "ros.mcap")
    # the same refusal on a cut file, found by the stream scan
    data = (tmp_path / "newer.mcap").read_bytes()
    (tmp_path / "newer_cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordError, match="newer kth"):
        read_file(tmp_path / "newer_cut.mcap")

    code, out, err = _replay(capsys, bad)
    assert code == 2 and "not an MCAP file" in err and out == ""
    code, out, err = _replay(capsys, tmp_path / "newer.mcap")
    assert code == 2 and "upgrade kth" in err
    code, out, err = _replay(capsys, tmp_path / "nowhere")
    assert code == 2 and "does not exist" in err


def test_a_run_dir_with_a_file_missing_or_unreadable_is_partial(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "record").mkdir(parents=True)
    (run / "processes.json").write_text(json.dumps(
        [{"name": n, "pid": 1, "cmd": "x"} for n in ("env_server", "agent_0", "agent_1", "agent_2")]))
    for name in ("env_server", "agent_0"):
        r = Recorder(run / "record" / f"{name}.mcap", name, "r1", {}, {})
        r.tx(f"kth/r1/exp/{name}", "exp", b"e")
        r.close()
    (run / "record" / "agent_1.mcap").write_bytes(b"garbage, not mcap")
    rec = open_record(run)
    assert not rec.complete
    assert rec.missing == ["agent_2"]
    assert len(rec.problems) == 1 and "agent_1.mcap: not an MCAP file" in rec.problems[0]
    assert rec.counts() == {"experience": 2}  # what the readable files hold
    code, out, err = _replay(capsys, run)
    assert code == 1
    assert "PARTIAL" in out and "MISSING: agent_2" in out and "not an MCAP file" in out
    assert "partial" in err
    code, out, _ = _replay(capsys, run, "--json")
    res = json.loads(out)
    assert code == 1 and res["complete"] is False and res["missing"] == ["agent_2"]
    assert res["counts"]["experience"] == 2

    shutil.rmtree(run / "record")
    (run / "summary.json").write_text(json.dumps({"config": {"record": False}}))
    with pytest.raises(RecordError, match="not recorded"):
        open_record(run)


# ------------------------------------------------------------------------------ a real run
@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """A 10-episode kt-hybrid run across its switch (episode 5), with garbage put on the wire during it."""
    import zenoh

    from protocol.keys import Keys

    out = tmp_path_factory.mktemp("recorded-run")
    port, run_id = free_port(), "record-test"
    keys = Keys(run_id)
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch.run", "--scenario", "3a5m", "--method", "kt-hybrid", "--episodes", "10",
         "--switch-episode", "5", "--seed", "4", "--out", str(out), "--no-progress", "--run-id", run_id,
         "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        with connect(port) as session:
            started = threading.Event()
            sub = session.declare_subscriber(keys.progress, lambda s: started.set())
            assert started.wait(180), "the run did not start"
            session.put(keys.exp(0), b"\xc1 not msgpack", congestion_control=zenoh.CongestionControl.BLOCK)
            done = threading.Event()
            session.get(keys.advice(), zenoh.handlers.Callback(lambda r: None, done.set), payload=b"\xff\xfe",
                        target=zenoh.QueryTarget.ALL, timeout=5.0)
            assert done.wait(10)
            sub.undeclare()
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    return out


@pytest.mark.slow
def test_the_record_of_a_real_run_equals_its_counters(recorded_run, capsys):
    from launch.record import analysis as replay

    out = recorded_run
    summary = json.loads((out / "summary.json").read_text())
    ep = np.load(out / "episodes.npz")
    rec = open_record(out)
    assert rec.complete and sorted(rec.nodes) == ["agent_0", "agent_1", "agent_2", "env_server"]
    assert all(f.source == "summary" for f in rec.files) and rec.run_id == "record-test"
    sent, got = rec.counts(TX), rec.counts(RX)
    # sender side: one experience per broadcast, one advice_query per get, one advice_reply per reply
    for k in TRANSFER:
        assert sent.get(k, 0) == summary["transfer_messages"][k], k
        assert got.get(k, 0) == summary["received_messages"][k] == summary["deliveries_by_kind"][k], k
    assert sent["experience"] > 0 and sent["advice_query"] > 0  # both phases ran
    # the garbage: one exp reached the 3 agents, one query the 3 queryables; dropped, counted and recorded as such
    assert rec.counts(RX, REJECTED) == {"experience": 3, "advice_query": 3}
    assert summary["rejected_messages"] == {"exp": 3, "query": 3}
    # every node's own counters by type, except what an agent sends and receives after its report
    by_node = rec.by_node()
    for node, counters in summary["environment_messages"].items():
        mine = {k: v for k, v in by_node[node].items() if not k.endswith(("_rejected", "_late"))}
        extra = {k: mine[k] - counters.get(k, 0) for k in mine if mine[k] != counters.get(k, 0)}
        assert extra == ({} if node == "env_server" else {"report_tx": 1, "stop_rx": 1}), (node, extra)
    # per episode, as the agents counted them
    res = replay.analyse(rec)
    per_ep = np.array([[r[k] for k in TRANSFER] for r in res["transfer_per_episode"]])
    assert np.array_equal(per_ep, ep["messages"])
    assert res["bytes"]["experience"] > 0 and sum(r["bytes"] for r in res["timeline"]["rows"]) == sum(res["bytes"].values())

    code, text, _ = _replay(capsys, out, "--json")
    j = json.loads(text)
    assert code == 0 and j["summary_check"]["match"]
    assert {k: j["counts"][k] for k in TRANSFER} == summary["transfer_messages"]
    assert j["counts"]["obs"] == summary["environment_messages"]["env_server"]["obs_tx"]
    assert j["counts"]["state"] == summary["env_steps"] + summary["episodes"]


@pytest.mark.slow
@pytest.mark.parametrize("episode", [2, 8])  # Igniting, Boosting
def test_a_recorded_episode_replays_on_a_fresh_mnt(recorded_run, episode, tmp_path, capsys):
    from PIL import Image

    from launch.record import analysis as replay

    out = recorded_run
    ep = np.load(out / "episodes.npz")
    rec = open_record(out)
    e = replay.load_episode(rec, episode)
    drive = replay.redrive(e)
    assert drive["match"], drive["mismatches"]
    assert drive["outcomes"] == ep["outcomes"][episode].tolist() == drive["recorded_outcomes"]
    assert drive["steps"] == int(ep["steps"][episode])

    gif, png = tmp_path / "ep.gif", tmp_path / "ep.png"
    code, text, _ = _replay(capsys, out, "--episode", episode, "--render", gif)
    assert code == 0 and "every step equals the recorded state" in text
    with Image.open(gif) as im:
        assert im.n_frames == drive["steps"] + 1
    assert replay.render(e, png) == drive["steps"] + 1 and Image.open(png).size[0] > 0
    code, _, err = _replay(capsys, out, "--episode", 99)
    assert code == 2 and "episode 99 is not in the record" in err


@pytest.mark.slow
def test_replay_episode_prints_only_the_episode(recorded_run, capsys):
    code, text, _ = _replay(capsys, recorded_run, "--episode", 3)
    assert code == 0 and text.splitlines()[0].startswith("episode 3: ") and len(text.splitlines()) == 2
    assert "sent (tx" not in text and "timeline" not in text and "[" not in text  # no report, no Python lists


def test_render_without_episode_fails_before_reading(tmp_path, capsys):
    code, _, err = _replay(capsys, tmp_path / "no-such-run", "--render", tmp_path / "x.gif")
    assert code == 2 and "--render needs --episode K" in err  # said before the (missing) record is looked at


@pytest.mark.slow
@pytest.mark.parametrize("episode", [None, 7])
def test_export_foxglove_is_valid_json_under_its_schemas(recorded_run, episode, tmp_path, capsys):
    """The export read back with the mcap reader: every message validates against its channel's JSON Schema,
    the scenes are the recorded states, the per-step counts add up to the record's counts per episode."""
    import jsonschema
    from mcap.reader import make_reader

    from env_server.mnt_core import OUTCOME_NAMES
    from launch.record import analysis as replay
    from launch.record.foxglove import MESSAGES_TOPIC, SCENE_TOPIC

    out = tmp_path / "run.mcap"
    code, text, _ = _replay(capsys, recorded_run, "--export-foxglove", out, *(["--episode", episode] if episode else []))
    assert code == 0 and f"written {out}" in text
    ep = np.load(recorded_run / "episodes.npz")
    per_ep = {k: np.zeros(len(ep["steps"]), int) for k in TRANSFER}
    scenes = []
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == {SCENE_TOPIC: "json",
                                                                                     MESSAGES_TOPIC: "json"}
        assert {s.name: s.encoding for s in summary.schemas.values()} == {"foxglove.SceneUpdate": "jsonschema",
                                                                          "kth.StepMessages": "jsonschema"}
        docs = {s.name: json.loads(s.data) for s in summary.schemas.values()}
        for doc in docs.values():
            jsonschema.Draft202012Validator.check_schema(doc)
        validators = {name: jsonschema.Draft202012Validator(doc) for name, doc in docs.items()}
        for schema, channel, message in reader.iter_messages():
            body = json.loads(message.data)
            validators[schema.name].validate(body)  # raises on any message outside its schema
            if channel.topic == SCENE_TOPIC:
                scenes.append(body)
            else:
                for k in TRANSFER:
                    per_ep[k][body["episode"]] += body[k]
                assert body["total"] == sum(body[k] for k in TRANSFER)
    episodes = [episode] if episode is not None else range(len(ep["steps"]))
    assert len(scenes) == sum(int(ep["steps"][e]) + 1 for e in episodes)  # every step's state, 0 .. T
    for e in episodes:
        assert [per_ep[k][e] for k in TRANSFER] == ep["messages"][e].tolist()
    # the last scene is the last step of the last episode exported: its agents' outcomes as recorded
    last = replay.load_episode(open_record(recorded_run), episodes[-1]).states[-1]
    agents = {x["id"]: {kv["key"]: kv["value"] for kv in x["metadata"]} for x in scenes[-1]["entities"]
              if x["id"].startswith("agent_")}
    assert [agents[f"agent_{i}"]["outcome"] for i in range(3)] == [OUTCOME_NAMES[s] for s in last.status]
    mines = next(x for x in scenes[-1]["entities"] if x["id"] == "mines")["spheres"]
    assert sorted((s["pose"]["position"]["x"] - 0.5, 16 - s["pose"]["position"]["y"] - 0.5) for s in mines) == \
        sorted(map(tuple, last.mines.astype(float).tolist()))
    for i, b in enumerate(last.bearings.tolist()):  # heading: yaw atan2(-dy, dx) of the bearing (y up in the scene)
        q = next(x for x in scenes[-1]["entities"] if x["id"] == f"agent_{i}")["arrows"][0]["pose"]["orientation"]
        dx, dy = [(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)][b]
        yaw = 2 * np.arctan2(q["z"], q["w"])
        assert np.allclose([np.cos(yaw), np.sin(yaw)], np.array([dx, -dy]) / np.hypot(dx, dy))
    bad = json.loads(json.dumps(scenes[-1]))
    bad["entities"][0]["cubes"][0]["color"]["r"] = 2.0  # a colour outside 0..1 is caught: the schema is not empty
    with pytest.raises(jsonschema.ValidationError):
        validators["foxglove.SceneUpdate"].validate(bad)
    del bad["entities"][0]["cubes"][0]["color"]
    with pytest.raises(jsonschema.ValidationError):
        validators["foxglove.SceneUpdate"].validate(bad)


@pytest.mark.slow
def test_no_record(tmp_path, capsys):
    proc = subprocess.run([sys.executable, "-m", "launch.run", "--scenario", "3a5m", "--method", "idqn",
                           "--episodes", "1", "--out", str(tmp_path), "--no-progress", "--no-record"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert not (tmp_path / "record").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["record"] is None
    code, _, err = _replay(capsys, tmp_path)
    assert code == 2 and "not recorded" in err


def test_replay_of_a_record_of_the_old_schema_is_a_clear_error():
    import msgpack

    from env_server.mnt_core import scenario_config
    from launch.record.analysis import _decode

    ctx = m.Context.of(scenario_config("3a5m"))
    v1_action = msgpack.packb({"v": 1, "t": "act", "episode": 0, "step": 0, "agent": 0, "action": 1})
    with pytest.raises(RecordError, match=f"wire schema {m.SCHEMA_VERSION}.*schema version 1"):
        _decode(v1_action, ctx, m.Action)
    assert _decode(m.encode(m.Action(0, 0, 0, 1, 1)), ctx, m.Action).shared == 1
