"""The wire contract, checked by an agent written from it alone (``tests/conformance_agent.py``), with real processes.

* the agent joins a run beside real agent nodes; the run completes and the env server accepts its report;
* a rejected ``ready`` or ``report`` is answered with a typed ``error`` on ``ctl/error/agent_<i>``: the agent
  learns why at once, and the run's other nodes stop as protocol/README.md says;
* the contract documents state the schema version the code speaks, and the defaults the nodes have.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

from protocol import messages as m
from protocol.constants import TRANSFER_KINDS
from test_runtime import ROOT, connect, free_port

AGENT = ROOT / "tests" / "conformance_agent.py"
sys.path.insert(0, str(AGENT.parent))
import conformance_agent  # noqa: E402


def _env_server(out: Path, port: int, run_id: str, episodes: int, seed: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "env_server", "--scenario", "3a5m", "--method", "idqn",
                             "--episodes", str(episodes),
                             "--seed", str(seed), "--run-id", run_id, "--listen", f"tcp/127.0.0.1:{port}", "--out",
                             str(out), *extra], cwd=ROOT, stderr=subprocess.PIPE, text=True)


def _agent_node(agent: int, port: int, run_id: str, episodes: int, seed: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "agent_node", "--agent", str(agent), "--method", "idqn",
                             "--scenario", "3a5m", "--episodes", str(episodes), "--seed", str(seed), "--run-id",
                             run_id, "--connect", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)


def _outsider(agent: int, port: int, run_id: str, episodes: int, seed: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(AGENT), "--agent", str(agent), "--episodes", str(episodes),
                             "--seed", str(seed), "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}",
                             "--timeout", "300"], cwd=ROOT, stderr=subprocess.PIPE, text=True)


def _wait_alive(port: int, run_id: str, names: list[str], timeout: float = 120.0) -> None:
    """Until the nodes ``names`` of run ``run_id`` hold their liveliness tokens (they are connected)."""
    with connect(port) as session:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = session.liveliness().get(f"kth/{run_id}/ctl/alive/*", timeout=5)
            alive = {str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None}
            if set(names) <= alive:
                return
            time.sleep(0.2)
    pytest.fail(f"{names} did not connect within {timeout:g} s")


def _finish(procs: list[subprocess.Popen], timeout: float = 300.0) -> list[tuple[int, str]]:
    """(exit code, stderr) of every process; kills those that outlive ``timeout``."""
    out = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=timeout)
            out.append((p.returncode, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return out


@pytest.mark.slow
def test_an_agent_written_from_the_contract_joins_a_run_beside_agent_nodes(tmp_path):
    port, run_id, episodes, seed = free_port(), "conformance", 8, 3
    procs = [_env_server(tmp_path, port, run_id, episodes, seed, "--ready-timeout", "150"),
             _agent_node(0, port, run_id, episodes, seed),
             _agent_node(1, port, run_id, episodes, seed), _outsider(2, port, run_id, episodes, seed)]
    results = _finish(procs)
    for code, err in results:
        assert code == 0, err
    assert "stop, ok True: finished" in results[3][1]
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["ok"] and res["episodes_done"] == episodes and res["rejected_messages"] == {}
    assert set(res["agents"]) == {"agent_0", "agent_1", "agent_2"}  # every report accepted
    outsider = res["agents"]["agent_2"]
    assert outsider["env_messages"]["act_tx"] == outsider["agent_steps"] > 0
    assert outsider["episodes"] == episodes and outsider["sent"] == {k: 0 for k in TRANSFER_KINDS}
    # every agent acted exactly in the steps the env server counted for it
    assert sum(a["agent_steps"] for a in res["agents"].values()) == res["agent_steps"]
    assert outsider["env_messages"]["obs_rx"] == res["env_steps"] + episodes  # one obs per step, and a final one


def test_a_ready_of_another_schema_version_is_answered_with_a_fatal_error(tmp_path):
    """The outside implementer's first attempt: a ready of schema 1. The env server says why and aborts at once."""
    port, run_id = free_port(), "old-ready"
    server = _env_server(tmp_path, port, run_id, 4, 0, "--ready-timeout", "120")
    got: dict[str, dict] = {}
    done = threading.Event()
    try:
        with connect(port) as session:
            def keep(name):
                def on_sample(s):
                    got[name] = msgpack.unpackb(s.payload.to_bytes())
                    if "stop" in got and "error" in got:  # on two keys: they may come in either order
                        done.set()
                return on_sample

            subs = [session.declare_subscriber(f"kth/{run_id}/ctl/error/agent_1", keep("error")),
                    session.declare_subscriber(f"kth/{run_id}/ctl/stop", keep("stop"))]
            old = msgpack.packb({"v": 1, "t": "ready", "agent": 1, "scenario": "3a5m", "method": "idqn",
                                 "switch_episode": None, "episodes": 4, "seed": 0, "pid": 1, "host": "h",
                                 "start_episode": 0})
            t0 = time.monotonic()
            session.put(f"kth/{run_id}/ctl/ready/agent_1", old)
            assert done.wait(60), got
            waited = time.monotonic() - t0
            for s in subs:
                s.undeclare()
        (code, err), = _finish([server])
    finally:
        if server.poll() is None:
            server.kill()
    assert got["error"] == {"v": m.SCHEMA_VERSION, "t": "error", "agent": 1, "about": "ready", "fatal": True,
                            "reason": f"schema version 1, expected {m.SCHEMA_VERSION}"}
    assert got["stop"]["ok"] is False and "the ready of agent_1 was rejected: schema version 1" in got["stop"]["reason"]
    assert waited < 30 and code == 3, err  # not the 120 s ready timeout
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["rejected_messages"] == {"ready": 1} and res["env_messages"]["error_tx"] == 1


@pytest.mark.slow
def test_an_agent_node_whose_ready_is_rejected_says_why_and_exits_non_zero(tmp_path):
    """agent_2 runs another seed: it exits 5 naming the difference; the env server aborts (3), the others stop."""
    port, run_id, episodes = free_port(), "bad-seed", 4
    procs = [_env_server(tmp_path, port, run_id, episodes, 0, "--ready-timeout", "200"),
             _outsider(0, port, run_id, episodes, 0), _outsider(1, port, run_id, episodes, 0)]
    _wait_alive(port, run_id, ["agent_0", "agent_1"])  # connected before the run is aborted, so they see its stop
    procs.append(_agent_node(2, port, run_id, episodes, 99))
    (env_code, env_err), (c0, e0), (c1, _), (c2, e2) = _finish(procs)
    reason = "agent_2 runs scenario 3a5m, 4 episodes, seed 99; the env server runs 3a5m, 4 episodes, seed 0"
    assert c2 == 5 and f"the env server rejected this node's ready: {reason}" in e2, e2
    assert env_code == 3 and f"the ready of agent_2 was rejected: {reason}" in env_err, env_err
    assert (c0, c1) == (4, 4) and "stop, ok False: the ready of agent_2 was rejected" in e0, e0
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["ok"] is False and res["episodes_done"] == 0 and res["rejected_messages"] == {"ready": 1}


@pytest.mark.slow
@pytest.mark.parametrize("edit,needle", [
    (lambda r: r | {"env_messages": r["env_messages"] | {"acts_sent": 1}}, "env_messages key 'acts_sent'"),
    (lambda r: r | {"timings": {"get_rtt_ms_p50": "fast"}}, "timings[get_rtt_ms_p50] must be a float"),
], ids=["unknown env_messages key", "malformed timings"])
def test_a_malformed_report_is_rejected_counted_and_answered(tmp_path, edit, needle):
    """Three contract agents; agent_2's report is malformed: it hears why and the run aborts without its report."""
    port, run_id, episodes, seed = free_port(), "bad-report", 3, 1
    procs = [_env_server(tmp_path, port, run_id, episodes, seed, "--ready-timeout", "60"),
             _outsider(0, port, run_id, episodes, seed),
             _outsider(1, port, run_id, episodes, seed)]
    args = conformance_agent.parser().parse_args(["--agent", "2", "--episodes", str(episodes), "--seed", str(seed),
                                                  "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}"])
    try:
        own = conformance_agent.run(args, edit_report=edit)
    finally:
        results = _finish(procs)
    (env_code, env_err), (c0, e0), (c1, _) = results
    assert own == 5
    assert env_code == 3 and "the report of agent_2 was rejected" in env_err and needle in env_err, env_err
    assert (c0, c1) == (4, 4) and "stop, ok False" in e0
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["episodes_done"] == episodes and "agent_2" not in res["agents"]
    assert res["rejected_messages"] == {"report": 1} and res["env_messages"]["error_tx"] == 1


# --------------------------------------------------------------------------------- the documents
CONTRACT = ROOT / "protocol" / "README.md"
GUIDE = ROOT / "docs" / "protocol.md"


def test_the_documents_state_the_schema_version_the_code_speaks():
    versions = []
    for doc in (CONTRACT, GUIDE):
        text = doc.read_text()
        versions += [int(v) for v in re.findall(r'"v":\s*(\d+)', text)]
        versions += [int(v) for v in re.findall(r"schema version (\d+)", text)]
    assert versions and set(versions) == {m.SCHEMA_VERSION}, versions
    assert conformance_agent.SCHEMA_VERSION == m.SCHEMA_VERSION


def test_the_example_agent_imports_nothing_of_the_project():
    tree = ast.parse(AGENT.read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert names - set(sys.stdlib_module_names) == {"zenoh", "msgpack"}


def test_the_documented_defaults_are_the_nodes():
    """docs/protocol.md's table of node options names each default the nodes have."""
    from agent_node.node import build_parser as agent_parser
    from env_server.node import build_parser as env_parser

    rows = dict(re.findall(r"^\| `--([a-z-]+)` \| `python -m \w+` \| ([0-9.]+) s \|", GUIDE.read_text(), re.M))
    want = {a.option_strings[0][2:]: a.default for p in (env_parser(), agent_parser()) for a in p._actions
            if a.dest.endswith("_timeout")}
    assert {k: float(v) for k, v in rows.items()} == want
