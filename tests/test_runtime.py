"""The distributed runtime with real processes and real Zenoh sessions (no mocks).

``kth run`` and ``SweepEngine`` must give the same episodes (each agent's outcome in each
episode) and the same transfer-message counts for the same config and seed, for every method;
a child that dies makes ``kth run`` fail naming it; configuration errors fail before any child
starts; malformed messages are dropped, counted, and the run goes on.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agent_node.accounting import TRANSFER_KINDS, receivers
from agent_node.methods import REGISTRY, make_method
from env_server.mnt_core import Outcome, scenario_config
from launch.reading_sets import beyond
from launch.sweep.engine import SweepEngine
from protocol.session import free_port

ROOT = Path(__file__).resolve().parent.parent


def kth_run(out: Path, method: str, episodes: int, seed: int, *extra: str, cli: bool = True, timeout: float = 300):
    """``kth run`` (``python -m launch run``); ``cli=False``: ``python -m launch.run``, the same command
    without importing every other subcommand (seconds faster on a busy machine)."""
    entry = ["launch", "run"] if cli else ["launch.run"]
    cmd = [sys.executable, "-m", *entry, "--scenario", "3a5m", "--method", method, "--episodes",
           str(episodes), "--seed", str(seed), "--out", str(out), "--no-progress", *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def engine(method: str, episodes: int, seed: int, switch: int | None = None, env: dict | None = None,
           learner: dict | None = None, transfer: dict | None = None):
    """Per-episode outcomes (E, n) and transfer messages (E, 3) of the in-process engine, one seed."""
    import torch

    from agent_node.learner import LearnerConfig
    from agent_node.transfer import TransferConfig

    torch.set_num_threads(1)  # as the agent nodes; also far faster for one seed on a busy machine
    tc = TransferConfig(**(transfer or {}))
    eng = SweepEngine(scenario_config("3a5m", **(env or {})), make_method(method, episodes, switch, tc), episodes,
                      seeds=[seed], learner_cfg=LearnerConfig(**(learner or {})), transfer_cfg=tc)
    outcomes, messages = [], []
    for e in range(episodes):
        r = eng.run_episode(e)
        outcomes.append(r.outcomes[0])
        messages.append(r.messages[0])
    return np.array(outcomes), np.array(messages)


def default_learner_path() -> str:
    """The learner step agents of the default learner options on 3a5m take here: ``c`` or ``torch``."""
    from agent_node import kernel
    from agent_node.config import LearnerConfig

    cfg = LearnerConfig()
    return "c" if kernel.for_shape(cfg.hidden, cfg.batch_size, scenario_config("3a5m").obs_dim) else "torch"


def learners(path: str, n: int = 3) -> dict:
    """``summary.json``'s ``learners`` of a run whose n agents all take ``path`` (torch imported only for it)."""
    return {f"agent_{i}": {"path": path, "torch_imported": path == "torch"} for i in range(n)}


def connect(port: int, timeout: float = 120.0):
    """A client session to the router of a run on ``tcp/127.0.0.1:port``, retried until the env server listens."""
    from protocol.session import SessionError, open_session

    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session("client", connect=[f"tcp/127.0.0.1:{port}"])
        except SessionError:
            if time.monotonic() > deadline:
                pytest.fail("the run's router never came up")
            time.sleep(0.2)


#: Every registered method: 20 episodes (eTL 15, the shortest run that shows its advice; a switching method 24 with its
#: switch at 8, so that both phases play).
CASES = [(name, 24 if spec.schedule.switch else 15 if name == "etl" else 20, 8 if spec.schedule.switch else None)
         for name, spec in REGISTRY.items()]


@pytest.mark.slow
@pytest.mark.parametrize("method,episodes,switch", CASES, ids=[c[0] for c in CASES])
def test_run_matches_engine(tmp_path, method, episodes, switch):
    seed = 11
    extra = ("--switch-episode", str(switch)) if switch is not None else ()
    proc = kth_run(tmp_path, method, episodes, seed, *extra, cli=method == "idqn")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    ep = np.load(tmp_path / "episodes.npz")
    outcomes, messages = engine(method, episodes, seed, switch)

    assert np.array_equal(ep["outcomes"], outcomes), "episodes differ from the engine's"
    assert np.array_equal(ep["messages"], messages), "per-episode transfer messages differ from the engine's"
    assert summary["transfer_messages"] == {k: int(messages[:, i].sum()) for i, k in enumerate(TRANSFER_KINDS)}
    assert summary["deliveries"] == sum(int(messages[:, i].sum()) * receivers(k, 3) for i, k in enumerate(TRANSFER_KINDS))
    assert summary["advice_timeouts"] == 0
    assert summary["rejected_messages"] == {}
    # every message a node counted as sent was received by the others it was meant for
    rec = summary["received_messages"]
    assert rec["experience"] == 2 * summary["transfer_messages"]["experience"]
    assert rec["advice_query"] == 2 * summary["transfer_messages"]["advice_query"]
    assert rec["advice_reply"] == summary["transfer_messages"]["advice_reply"]
    assert summary["success_rate"] == pytest.approx(float((outcomes == Outcome.TARGET).mean()))
    assert set(summary["peak_rss_mib"]) == {"launcher", "env_server", "agent_0", "agent_1", "agent_2"}
    assert summary["learners"] == learners(default_learner_path())  # on the kernel path no agent imports torch
    assert summary["env_steps_per_s"] > 0 and summary["wall_s"] > 0
    if method == "kt-hybrid":  # Igniting (sharing) before the switch, Boosting (advice) from it on
        assert messages[:switch, 0].sum() > 0 and messages[:switch, 1:].sum() == 0
        assert messages[switch:, 0].sum() == 0 and messages[switch:, 1].sum() > 0
    # it sends what the registry says it sends (a reply needs a qualified advisor, which a short run may not have)
    for i, kind in enumerate(TRANSFER_KINDS):
        if kind not in REGISTRY[method].sends():
            assert messages[:, i].sum() == 0, kind
        elif kind != "advice_reply":
            assert messages[:, i].sum() > 0, kind
    if (tmp_path / "metrics.parquet").exists():
        import pyarrow.parquet as pq

        table = pq.read_table(tmp_path / "metrics.parquet")
        assert int(np.asarray(table["experience"]).sum()) == int(messages[:, 0].sum())


@pytest.mark.slow
def test_learner_transfer_and_environment_overrides_reach_every_node(tmp_path):
    """The options kth sweep takes, given to kth run: the run equals the engine with the same overrides."""
    env, learner, transfer = {"max_steps": 20, "n_mines": 3}, {"lr": 0.2, "batch_size": 8}, {"etl_mutation": 0.3}
    r = kth_run(tmp_path, "etl", 6, 4, "--max-steps", "20", "--n-mines", "3", "--lr", "0.2", "--batch-size", "8",
                "--etl-mutation", "0.3", cli=False)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["scenario"] == "3a5m+max_steps=20,n_mines=3"
    assert tuple(beyond("reference", s["config"][k]) for k in ("env_overrides", "learner", "transfer")) == (
        env, learner, transfer)  # the options given, beside the reading set's values
    outcomes, messages = engine("etl", 6, 4, env=env, learner=learner, transfer=transfer)
    ep = np.load(tmp_path / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes) and np.array_equal(ep["messages"], messages)
    assert ep["steps"].max() <= 20
    assert s["learners"] == learners("torch")  # minibatches of 8: the torch path, imported by the agents that use it
    plain, _ = engine("etl", 6, 4)
    assert not np.array_equal(plain, outcomes)  # the overrides change the episodes: the comparison can fail


@pytest.mark.slow
def test_malformed_messages_are_dropped_counted_and_the_run_goes_on(tmp_path):
    """Garbage on every kind of key during a metl-es run: rejected, counted, and the episodes still match."""
    import zenoh

    from protocol import messages as m
    from protocol.keys import Keys

    port, run_id, episodes, seed = free_port(), "garbage-test", 15, 5
    keys = Keys(run_id)
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch", "run", "--scenario", "3a5m", "--method", "metl-es", "--episodes",
         str(episodes), "--seed", str(seed), "--out", str(tmp_path), "--no-progress", "--run-id", run_id,
         "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        with connect(port) as session:
            started = threading.Event()
            sub = session.declare_subscriber(keys.progress, lambda s: started.set())
            assert started.wait(120), "the run did not start"
            bad_version = msgpack.packb({"v": 99, "t": "exp", "episode": 0, "step": 0, "sender": 2})
            stale_action = m.encode(m.Action(0, 0, 1, 2))  # episode 0 is over
            foreign = m.encode(m.Stop(True, "not an observation"))
            put = lambda k, p: session.put(k, p, congestion_control=zenoh.CongestionControl.BLOCK)  # noqa: E731
            put(keys.exp(0), b"\xc1 not msgpack")
            put(keys.exp(9), b"\x93\x01\x02\x03")
            put(keys.exp(2), bad_version)
            put(keys.act(1), stale_action)
            put(keys.obs(0), foreign)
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
    summary = json.loads((tmp_path / "summary.json").read_text())
    rej = summary["rejected_messages"]
    # each of the 3 garbage exps reaches all 3 agents (the injector is remote to every one), the query all 3 queryables
    assert rej == {"exp": 9, "act": 1, "obs": 1, "query": 3}, rej
    outcomes, messages = engine("metl-es", episodes, seed)
    ep = np.load(tmp_path / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes) and np.array_equal(ep["messages"], messages)
    logs = (tmp_path / "logs" / "agent_1.log").read_text()
    assert logs.count("rejected a 'exp' message") == 1  # logged once per kind


@pytest.mark.slow
def test_an_advisor_that_does_not_answer_is_skipped_and_counted(tmp_path):
    """A queryable on advice/* that holds its first queries: those gets time out, are counted, the run goes on."""
    from protocol.keys import Keys

    port, run_id = free_port(), "silent-advisor"
    keys = Keys(run_id)
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch.run", "--scenario", "3a5m", "--method", "etl", "--episodes", "4",
         "--seed", "3", "--out", str(tmp_path), "--no-progress", "--run-id", run_id, "--query-timeout", "0.5",
         "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    held = []
    try:
        with connect(port) as session:
            def on_query(q):
                if len(held) < 3:
                    held.append(q)  # never answered, never dropped: the asker waits for its timeout
                else:
                    q.drop()

            silent = session.declare_queryable(keys.advice(9), on_query)
            _, err = proc.communicate(timeout=300)
            for q in held:
                q.drop()
            silent.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(held) == 3
    assert summary["advice_timeouts"] == 3
    assert sum("timed out" in (tmp_path / "logs" / f"agent_{i}.log").read_text() for i in range(3)) >= 1


def _wait_for(path: Path, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        time.sleep(0.1)
    pytest.fail(f"{text!r} never appeared in {path}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _kill_run(proc: subprocess.Popen, out: Path) -> None:
    """A test's clean-up: SIGKILL the launcher and every child it listed (each in a process group of its own), so
    that a failing test leaves no long run behind."""
    if proc.poll() is None:
        proc.kill()
    try:
        children = json.loads((out / "processes.json").read_text())
    except (OSError, ValueError):
        return
    for c in children:
        try:
            os.killpg(c["pid"], signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _sigint_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_stop_signal_to_the_launcher_stops_every_child(tmp_path, sig):
    """Ctrl-C or ``kill`` (SIGHUP takes the same path): the launcher stops its children (in sessions of their own,
    which the signal does not reach) and exits 130. It starts with SIGINT ignored, as ``kth run &`` in a script does."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "launch", "run", "--method", "idqn", "--episodes", "100000", "--out", str(tmp_path),
         "--no-progress"], cwd=ROOT, stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_ignored)
    try:
        _wait_for(tmp_path / "logs" / "env_server.log", "agents ready", 120)
        procs = [p["pid"] for p in json.loads((tmp_path / "processes.json").read_text())]
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        _kill_run(proc, tmp_path)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not any(_alive(pid) for pid in procs)


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGINT], ids=["hang-up", "ctrl-c"])
def test_a_node_started_by_hand_closes_on_a_stop_signal(tmp_path, sig):
    """An agent started by hand (SIGINT inherited ignored, as with ``&`` in a script), waiting for its env server:
    its terminal closing or a Ctrl-C ends it as an interruption (exit 130, "interrupted" in its log)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "agent_node", "--agent", "0", "--method", "idqn", "--episodes", "5",
                             "--run-id", "hup", "--connect", f"tcp/127.0.0.1:{free_port()}", "--out", str(tmp_path)],
                            cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True, preexec_fn=_sigint_ignored)
    try:
        time.sleep(3.0)  # past start-up: retrying its connection
        assert proc.poll() is None
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err


@pytest.mark.slow
def test_nodes_started_by_hand(tmp_path):
    """The env server as the router (--listen), the agents as its clients (--connect): the run a host list would start."""
    port, run_id = free_port(), "by-hand"
    common = ["--scenario", "3a5m", "--episodes", "6", "--seed", "2", "--run-id", run_id]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    agents = [subprocess.Popen([sys.executable, "-m", "agent_node", "--agent", str(i), "--method", "etl", *common,
                                "--connect", f"tcp/127.0.0.1:{port}", "--out", str(tmp_path)],
                               cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True) for i in range(3)]
    time.sleep(1.0)  # agents first: they retry until the env server listens
    server = subprocess.Popen([sys.executable, "-m", "env_server", *common, "--method", "etl",
                               "--listen", f"tcp/127.0.0.1:{port}",
                               "--out", str(tmp_path)], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        assert server.wait(180) == 0, server.stderr.read()
        for a in agents:
            assert a.wait(60) == 0, a.stderr.read()
    finally:
        for p in [server, *agents]:
            if p.poll() is None:
                p.kill()
    res = json.loads((tmp_path / "env_results.json").read_text())
    assert res["ok"] and res["episodes_done"] == 6 and res["method"] == "etl" and len(res["agents"]) == 3
    outcomes, messages = engine("etl", 6, 2)
    ep = np.load(tmp_path / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes) and np.array_equal(ep["messages"], messages)


#: Every reading of docs/spec.md set away from its default (the first case), and the advice readings with advice on.
READINGS = {
    "all": (["--boost-learning", "window", "--boost-window", "40", "--boost-lr", "0.25", "--boost-advice", "off",
             "--tau-unit", "episodes", "--share-a", "4", "--share-b", "0.002", "--ask-prob", "0.5",
             "--collision", "terminal", "--n-agents", "4"],
            {"collision": "terminal", "n_agents": 4},
            {"boost_learning": "window", "boost_window": 40, "boost_lr": 0.25, "boost_advice": "off",
             "tau_unit": "episodes", "share_a": 4.0, "share_b": 0.002, "ask_prob": 0.5}),
    "advice": (["--boost-learning", "replay", "--boost-lr", "0.3", "--ask-prob", "0.5", "--collision", "terminal"],
               {"collision": "terminal"}, {"boost_learning": "replay", "boost_lr": 0.3, "ask_prob": 0.5}),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(READINGS))
def test_run_matches_engine_with_readings_off_their_defaults(tmp_path, case):
    argv, env, transfer = READINGS[case]
    episodes, switch, seed = 12, 4, 5
    proc = kth_run(tmp_path, "kt-hybrid", episodes, seed, "--switch-episode", str(switch), *argv, cli=False)
    assert proc.returncode == 0, proc.stderr
    outcomes, messages = engine("kt-hybrid", episodes, seed, switch, env=env, transfer=transfer)
    ep = np.load(tmp_path / "episodes.npz")
    assert np.array_equal(ep["outcomes"], outcomes), "episodes differ from the engine's"
    assert np.array_equal(ep["messages"], messages), "per-episode transfer messages differ from the engine's"
    n = env.get("n_agents", 3)
    assert ep["outcomes"].shape == (episodes, n)
    assert messages[:switch, 0].sum() > 0 and messages[switch:, 0].sum() == 0
    assert (messages[switch:, 1].sum() > 0) == (case == "advice")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["rejected_messages"] == {} and summary["advice_timeouts"] == 0
    run_cfg = json.loads((tmp_path / "run_config.json").read_text())
    # the options given, beside the default reading set's values that every config writes out
    assert run_cfg["reading_set"] == "reference"
    assert beyond("reference", run_cfg["env_overrides"]) == env and beyond("reference", run_cfg["transfer"]) == transfer
    assert summary["readings"]["collision"] == "terminal" and summary["readings"]["n_agents"] == n


# ------------------------------------------------------------------ configuration errors
def _run_cli(tmp_path, capsys, *argv):
    from launch.commands.run import standalone

    code = standalone(["--out", str(tmp_path), "--no-progress", *argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv,needle", [
    (("--method", "qmix"), "unknown method"),
    (("--scenario", "4a4m"), "unknown scenario"),
    (("--listen", "bogus"), "bad endpoint"),
    (("--listen", "tcp/127.0.0.1:70000"), "outside 1..65535"),
    (("--method", "kt-hybrid", "--episodes", "10", "--switch-episode", "20"), "beyond"),
    (("--method", "idqn", "--switch-episode", "5"), "switch"),
    (("--method", "etl", "--switch-episode", "auto"), "etl' has no phase switch"),
    (("--method", "kt-hybrid", "--switch-delta", "0.1"), "--switch-delta applies to --switch-episode auto"),
    (("--episodes", "0"), "episodes"),
    (("--run-id", "a/b"), "run id"),
    (("--lr", "0"), "lr must be > 0"),
    (("--max-steps", "0"), "--max-steps must be >= 1"),
    (("--checkpoint-every", "0"), "--checkpoint-every must be >= 1"),
])
def test_config_errors_fail_before_any_child_starts(tmp_path, capsys, argv, needle):
    code, err = _run_cli(tmp_path, capsys, *argv)
    assert code == 2
    assert needle in err
    assert not (tmp_path / "processes.json").exists() and not (tmp_path / "logs").exists()


def test_port_in_use_fails_before_any_child_starts(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        code, err = _run_cli(tmp_path, capsys, "--method", "idqn", "--listen", f"tcp/127.0.0.1:{s.getsockname()[1]}")
    assert code == 2
    assert "address already in use" in err
    assert not (tmp_path / "processes.json").exists()


def test_previous_run_needs_force(tmp_path, capsys):
    (tmp_path / "summary.json").write_text("{}")
    code, err = _run_cli(tmp_path, capsys, "--method", "idqn")
    assert code == 2 and "--force" in err


@pytest.mark.slow
def test_run_matches_engine_with_each_agents_own_switch(tmp_path):
    """--switch-episode auto: each agent switches by its own Page-Hinkley test (here at its first success, lambda
    0.5), so the engine plays agents of one field in different phases; kth run gives the same episodes, messages
    and switch episodes."""
    from agent_node import switching
    from agent_node.learner import LearnerConfig
    from agent_node.transfer import TransferConfig

    seed, episodes = 3, 40
    proc = kth_run(tmp_path, "kt-hybrid", episodes, seed, "--switch-episode", "auto", "--switch-lambda", "0.5",
                   cli=False)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    ep = np.load(tmp_path / "episodes.npz")
    tc = TransferConfig(switch_lambda=0.5)
    eng = SweepEngine(scenario_config("3a5m"), make_method("kt-hybrid", episodes, "auto", tc), episodes, seeds=[seed],
                      learner_cfg=LearnerConfig(), transfer_cfg=tc)
    results = [eng.run_episode(e) for e in range(episodes)]
    first = switching.switch_episodes(eng.learner.rule_state)
    boosting = np.array([r.boosting[0] for r in results])
    assert len(set(first.tolist())) > 1 and (first > 0).all(), "the agents should switch at different episodes"
    assert (boosting.argmax(0) == first).all()
    assert summary["switch_episodes"] == {f"agent_{i}": int(e) for i, e in enumerate(first)}
    from protocol import messages as m
    from protocol.recording import TX, open_record
    ctx = m.Context.of(scenario_config("3a5m"))
    reports = [m.decode(r.data, ctx, m.Report) for r in open_record(tmp_path).messages(["report"], TX)]
    assert {f"agent_{r.agent}": r.switch_episode for r in reports} == summary["switch_episodes"]  # in the record
    assert np.array_equal(ep["outcomes"], np.array([r.outcomes[0] for r in results]))
    assert np.array_equal(ep["messages"], np.array([r.messages[0] for r in results]))
    mixed = boosting.any(1) & ~boosting.all(1)  # episodes with both phases in the field: sharing and advice
    messages = np.array([r.messages[0] for r in results])
    assert messages[mixed, 0].sum() > 0 and messages[mixed, 1].sum() > 0
    assert summary["rejected_messages"] == {} and summary["advice_timeouts"] == 0
