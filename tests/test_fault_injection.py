"""A broken or hostile peer is reported, attributed and survived: each fault of the contract on real processes.

One env server and three agents written from the contract (``tests/conformance_agent.py``); agent_2 misbehaves
in one way (``--fault``). Each case asserts every process's exit code, the reason of the env server's ``stop``
(as the agents print it and as ``env_results.json`` keeps it), what the env server rejected, and that no log
holds a traceback.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from test_conformance import AGENT, _env_server, _finish, _wait_alive
from test_runtime import ROOT, free_port

EPISODES, SEED, T = 3, 0, "5"  # T: the env server's action and report timeouts (the faults that are waited out)
STEP = "episode 0 step 2"  # conformance_agent.FAULT_STEP
NO_ACTION = f"no action from agent_2 for {STEP} within 5 s"
REJECTED_ACTION = f"{NO_ACTION}; the last action on agent_2's key was rejected: "

# fault: (env server's exit code, agent_2's, the other agents', the stop's reason (its start), rejected messages)
CASES = {
    "stall": (3, 4, 4, NO_ACTION, {}),
    "action-true": (3, 4, 4, REJECTED_ACTION + "act: action must be an integer, got bool", {"act": 1}),
    "action-7": (3, 4, 4, REJECTED_ACTION + "act: action = 7 is outside 0..4", {"act": 1}),
    "shared-1": (3, 4, 4, REJECTED_ACTION + "act: shared = 1; idqn shares nothing in episode 0", {"act": 1}),
    "wrong-step": (3, 4, 4, REJECTED_ACTION + "action of agent_2 for episode 0 step 3 when none is expected from it",
                   {"act": 1}),
    "conflicting-ready": (3, 5, 4, "the ready of agent_2 was rejected: agent_2 runs method idqn (switch 5); the env "
                                   "server runs idqn (switch None)", {"ready": 1}),
    "late-ready": (0, 0, 0, "finished", {"ready": 1}),
    "no-report": (3, 4, 4, "no final report from agent_2 within 5 s", {}),
    "steps-off-by-5": (3, 5, 4, "the report of agent_2 was rejected: report of agent_2: agent_steps = ", {"report": 1}),
    "empty-env-messages": (3, 5, 4, "the report of agent_2 was rejected: report of agent_2: act_tx = 0 (left out), "
                                    "the env server counted ", {"report": 1}),
    "extra-row": (3, 5, 4, f"the report of agent_2 was rejected: report: sent_per_episode holds {8 * 3 * 4} bytes, "
                           f"4 rows of 3 int64; episodes = {EPISODES} needs {EPISODES} rows", {"report": 1}),
}
#: What agent_2 hears in an ``error`` (``about``: reason) besides the stop, where the env server answers its fault.
ANSWERS = {
    "action-true": "act: act: action must be an integer", "action-7": "act: act: action = 7",
    "shared-1": "act: act: shared = 1", "wrong-step": "act: action of agent_2 for episode 0 step 3",
    "late-ready": "ready: agent_2 runs scenario 3a5m, 3 episodes, seed 1; the env server runs 3a5m, 3 episodes, seed 0",
}


def _agent(agent: int, port: int, run_id: str, *fault: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(AGENT), "--agent", str(agent), "--episodes", str(EPISODES), "--seed",
                             str(SEED), "--run-id", run_id, "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "120",
                             *fault], cwd=ROOT, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.parametrize("fault", list(CASES))
def test_a_faulty_agent_is_reported_attributed_and_survived(tmp_path, fault):
    env_code, faulty_code, other_code, reason, rejected = CASES[fault]
    port, run_id = free_port(), f"fault-{fault}"
    procs = [_env_server(tmp_path, port, run_id, EPISODES, SEED, "--ready-timeout", "120", "--action-timeout", T,
                         "--report-timeout", T), _agent(0, port, run_id), _agent(1, port, run_id)]
    try:
        _wait_alive(port, run_id, ["env", "agent_0", "agent_1"])  # connected before any abort, so they see its stop
    except BaseException:
        _finish(procs, timeout=1)
        raise
    procs.append(_agent(2, port, run_id, "--fault", fault))
    (env, env_err), (c0, e0), (c1, e1), (c2, e2) = _finish(procs, timeout=180)
    logs = {"env_server": env_err, "agent_0": e0, "agent_1": e1, "agent_2": e2}
    assert not [name for name, log in logs.items() if "Traceback" in log], logs
    assert (env, c2, c0, c1) == (env_code, faulty_code, other_code, other_code), logs
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["ok"] is (env_code == 0) and res["reason"].startswith(reason), (res["reason"], reason)
    for name, code in (("agent_0", c0), ("agent_1", c1), ("agent_2", c2)):  # every agent heard the same stop...
        heard = f"{name}: stop, ok {env_code == 0}: {res['reason']}" in logs[name]
        assert heard or name == "agent_2" and code == 5 and "agent_2: the env server rejected a" in e2, logs[name]
    if env_code:
        assert f"run aborted: {res['reason']}" in env_err
    assert res["rejected_messages"] == rejected
    if fault in ANSWERS:  # the rejection was answered at once (not fatal: the action is waited out)
        assert f"agent_2: the env server rejected a {ANSWERS[fault]}" in e2, e2
    assert ("agent_2" in res["agents"]) is (env_code == 0)  # ... and its report counts only in a run that finished


def test_a_node_that_reaches_no_router_gives_up_as_a_wait_that_timed_out():
    """Nothing listens at --connect: the session retries, then raises Unreachable (the nodes exit 3, not 2)."""
    from protocol.session import SessionError, Unreachable, node_session

    with pytest.raises(Unreachable, match=r"retried for 1 s"):
        node_session(connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout=1.0)
    with pytest.raises(SessionError) as bad:  # a bad endpoint stays a configuration error
        node_session(connect=["tcp/127.0.0.1:0"], connect_timeout=1.0)
    assert not isinstance(bad.value, Unreachable)
