"""``kth run --from-sweep``: real processes from a sweep's kept state play the sweep's episodes; bytes on the wire."""

from __future__ import annotations

import json
import socket

import numpy as np
import pyarrow.parquet as pq
import pytest

from launch.sweep.config import SweepConfig
from protocol.socket_bytes import SocketBytes


# ------------------------------------------------------------------ the kernel's byte counts
def test_socket_bytes_counts_what_a_real_connection_carried():
    srv = socket.create_server(("127.0.0.1", 0))
    c = socket.create_connection(srv.getsockname())
    a, _ = srv.accept()
    c.sendall(b"x" * 12345)
    got = 0
    while got < 12345:
        got += len(a.recv(65536))
    a.sendall(b"y" * 100)
    assert len(c.recv(1000)) == 100
    sb = SocketBytes()
    sb.sample()
    t = sb.totals()
    assert t["connections"] == 2  # both ends of the connection are this process's; the listener carried nothing
    assert t["received"] == 12345 + 100
    assert 12345 + 100 <= t["sent"] <= 12345 + 100 + 2  # bytes_acked counts the SYN on an accepted socket
    c.close(), a.close(), srv.close()
    sb.sample()  # closed connections keep their last reading
    assert sb.totals() == t


# ------------------------------------------------------------------ bad input, before any process
def _fake_sweep(d, **kw):
    """A sweep directory with a config and one kept checkpoint name (bad input fails before reading it)."""
    cfg = SweepConfig(**({"methods": ["metl-es"], "seeds": 2, "seed": 3, "episodes": 50, "block": 5,
                          "keep_checkpoints_at": [10]} | kw))
    (d / "checkpoints").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"config": cfg.to_json()}))
    (d / "checkpoints" / "metl-es.ep10.pt").write_bytes(b"")
    return d


@pytest.mark.parametrize("argv,needle", [
    (["--seed", "5", "--at-episode", "10", "--episodes", "5"], "holds no seed 5"),
    (["--seed", "3", "--at-episode", "15", "--episodes", "5"], "no checkpoint of metl-es at episode 15 (kept: 10)"),
    (["--seed", "3", "--at-episode", "10", "--episodes", "41"], "beyond the sweep's 50 episodes"),
    (["--seed", "3", "--at-episode", "10", "--episodes", "5", "--lr", "0.1"], "--lr 0.1 (the sweep's: 0.5)"),
    (["--seed", "3", "--at-episode", "10", "--episodes", "5", "--scenario", "5a10m"], "--scenario 5a10m"),
    (["--seed", "3", "--at-episode", "10", "--episodes", "5", "--max-steps", "20"], "--max-steps 20"),
    (["--seed", "3", "--at-episode", "10", "--episodes", "5", "--method", "etl"], "holds no method etl"),
    (["--seed", "3", "--at-episode", "10"], "needs --episodes M"),
])
def test_bad_from_sweep_requests_fail_in_one_line_before_any_process(tmp_path, capsys, argv, needle):
    from launch.cli import main

    sweep = _fake_sweep(tmp_path / "sweep")
    assert main(["run", "--from-sweep", str(sweep), *argv, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert not (tmp_path / "r").exists()


def test_from_sweep_on_a_directory_that_is_not_a_sweep(tmp_path, capsys):
    from launch.cli import main

    (tmp_path / "nosweep").mkdir()
    assert main(["run", "--from-sweep", str(tmp_path / "nosweep"), "--at-episode", "0", "--episodes", "1",
                 "--out", str(tmp_path / "r")]) == 2
    assert "not a kth sweep directory" in capsys.readouterr().err
    assert main(["run", "--from-sweep", str(tmp_path / "nosweep"), "--episodes", "1", "--out", str(tmp_path / "r")]) == 2
    assert "go together" in capsys.readouterr().err


def test_keep_checkpoints_at_must_name_block_starts():
    with pytest.raises(ValueError, match="not a block start"):
        SweepConfig(methods=["idqn"], episodes=50, block=10, keep_checkpoints_at=[15]).validate()
    with pytest.raises(ValueError, match="not a block start"):
        SweepConfig(methods=["idqn"], episodes=50, block=10, keep_checkpoints_at=[50]).validate()
    SweepConfig(methods=["idqn"], episodes=50, block=10, keep_checkpoints_at=[0, 40]).validate()


# ------------------------------------------------------------------ real processes against the sweep
@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    from launch.sweep.runner import prepare_dir, run_sweep

    out = tmp_path_factory.mktemp("sweep")
    cfg = SweepConfig(scenario="3a5m", methods=["metl-es", "kt-hybrid"], seeds=2, episodes=30, block=5,
                      switch_episode=10, keep_checkpoints_at=[5, 15], env_overrides={"max_steps": 15})
    cfg.validate()
    prepare_dir(out, cfg, force=False)
    assert run_sweep(out, cfg, progress=False).complete
    return out


def _block_rows(sweep_dir, method, seed, blocks):
    rows = pq.read_table(sweep_dir / "metrics.parquet").to_pylist()
    return {r["block"]: r for r in rows if r["method"] == method and r["seed"] == seed and r["block"] in blocks}


@pytest.mark.slow
@pytest.mark.parametrize("method,seed,at,m", [("metl-es", 1, 15, 5), ("kt-hybrid", 0, 5, 10)])
def test_from_sweep_plays_the_sweeps_episodes(sweep, tmp_path, capsys, method, seed, at, m):
    """Sharing (MeTL-ES) and advice (KT-Hybrid across its switch at 10: sharing 5..9, advice 10..14)."""
    from launch.cli import main

    out = tmp_path / "run"
    assert main(["run", "--from-sweep", str(sweep), "--method", method, "--seed", str(seed), "--at-episode", str(at),
                 "--episodes", str(m), "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert (s["episodes"], s["first_episode"], s["schedule_episodes"]) == (m, at, 30)
    sweep_outcomes = np.load(sweep / "outcomes" / f"{method}.npy")[seed - 0, at:at + m]
    assert np.array_equal(np.load(out / "episodes.npz")["outcomes"][at:at + m], sweep_outcomes)
    blocks = _block_rows(sweep, method, seed, range(at // 5, (at + m) // 5))
    for kind in ("experience", "advice_query", "advice_reply"):
        assert s["transfer_messages"][kind] == sum(b[kind] for b in blocks.values()), kind
    assert s["deliveries"] == sum(b["deliveries"] for b in blocks.values())
    assert s["agent_steps"] == sum(b["agent_steps"] for b in blocks.values())
    if method == "kt-hybrid":
        assert s["transfer_messages"]["experience"] > 0 and s["transfer_messages"]["advice_query"] > 0
    run_blocks = {r["block"]: r for r in pq.read_table(out / "metrics.parquet").to_pylist()}
    assert [r["episode_start"] for r in run_blocks.values()] == list(range(at, at + m, 5))

    # bytes: what the kernel counted on the sockets against the payloads the record holds
    sockets, payload = s["socket_bytes"], s["payload_bytes"]
    total = sockets["total"]
    assert abs(total["sent"] - total["received"]) <= 0.01 * total["sent"]  # loopback: every byte is seen twice
    agent_payload_rx = sum(v for v in payload["received"].values()) - payload["received"].get("act", 0) \
        - payload["received"].get("ready", 0) - payload["received"].get("report", 0)  # what the env server forwards
    assert sockets["env_server"]["sent"] > agent_payload_rx  # the router carried every delivery, framed
    assert sum(sockets[f"agent_{i}"]["sent"] for i in range(3)) > sum(
        payload["sent"][k] for k in ("experience", "act") if k in payload["sent"])

    capsys.readouterr()
    assert main(["replay", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"payload bytes sent (tx):             experience {payload['sent']['experience']}" in text
    assert f"env_server: {sockets['env_server']['sent']} / {sockets['env_server']['received']}" in text


@pytest.mark.slow
def test_from_sweep_continues_each_agents_own_switch(tmp_path, capsys):
    """--switch-episode auto: the sweep's state before episode 5 carries each agent's switch test; kth run from it
    plays the sweep's episodes 5..14 and finds the switches the sweep found there."""
    from launch.cli import main
    from launch.sweep.runner import prepare_dir, run_sweep

    sweep_dir = tmp_path / "sweep"
    cfg = SweepConfig(scenario="3a5m", methods=["kt-hybrid"], seeds=2, episodes=30, block=5, switch_episode="auto",
                      transfer={"switch_lambda": 0.5}, keep_checkpoints_at=[5], env_overrides={"max_steps": 15})
    cfg.validate()
    prepare_dir(sweep_dir, cfg, force=False)
    assert run_sweep(sweep_dir, cfg, progress=False).complete
    out = tmp_path / "run"
    assert main(["run", "--from-sweep", str(sweep_dir), "--method", "kt-hybrid", "--seed", "1", "--at-episode", "5",
                 "--episodes", "10", "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    sweep_outcomes = np.load(sweep_dir / "outcomes" / "kt-hybrid.npy")[1, 5:15]
    assert np.array_equal(np.load(out / "episodes.npz")["outcomes"][5:15], sweep_outcomes)
    found = json.loads((sweep_dir / "summary.json").read_text())["methods"]["kt-hybrid"]["switch_episodes"]["1"]
    assert any(e is not None and 5 < e <= 15 for e in found), "some agent should switch inside the run's window"
    assert s["switch_episodes"] == {f"agent_{i}": e if e is not None and e <= 15 else None
                                    for i, e in enumerate(found)}
    capsys.readouterr()
