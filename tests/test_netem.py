"""``kth run``'s nodes, started by hand as docs/usage.md shows, across two network namespaces over a faulty link.

The env server (the Zenoh router) is in one namespace, the agents in another; between them a link
that loses 5 % of the packets and delays each by 20 ms +- 5 ms (so reorders them), or goes down for
3 s mid-run. This kernel has no ``sch_netem``, so the link is two TUN devices and a user-space relay
(:mod:`lossy_link`) doing what ``tc qdisc ... netem loss 5% delay 20ms 5ms`` does on a veth pair.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_faults import N, assert_matches_engine
from test_runtime import ROOT

ENV_IP, AGENTS_IP = "10.78.0.1", "10.78.0.2"


def _sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30)


@contextlib.contextmanager
def faulty_hosts(loss: float = 0.0, delay_ms: float = 0.0, jitter_ms: float = 0.0):
    """Two namespaces joined by the relay; yields (env namespace, agents namespace, env-side device)."""
    if shutil.which("ip") is None or not os.path.exists("/dev/net/tun") or os.geteuid() != 0:
        pytest.skip("needs root, iproute2 and /dev/net/tun for network namespaces and TUN devices")
    tag = f"{os.getpid() % 100000}"
    ns_env, ns_agents, dev_env, dev_agents = f"kth-fe-{tag}", f"kth-fa-{tag}", f"kthfe{tag}", f"kthfa{tag}"
    relay = subprocess.Popen([sys.executable, str(Path(__file__).with_name("lossy_link.py")), dev_env, dev_agents,
                              "--loss", str(loss), "--delay-ms", str(delay_ms), "--jitter-ms", str(jitter_ms)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    made: list[str] = []
    try:
        if relay.stdout.readline().strip() != "ready":
            pytest.skip(f"cannot make TUN devices: {relay.stderr.read().strip()}")
        for ns in (ns_env, ns_agents):
            r = _sh("ip", "netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot make a network namespace: {r.stderr.strip()}")
            made.append(ns)
        for ns, dev, ip in ((ns_env, dev_env, ENV_IP), (ns_agents, dev_agents, AGENTS_IP)):
            for cmd in (("ip", "link", "set", dev, "netns", ns), ("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev),
                        ("ip", "-n", ns, "link", "set", dev, "up"), ("ip", "-n", ns, "link", "set", "lo", "up")):
                r = _sh(*cmd)
                if r.returncode != 0:
                    pytest.skip(f"cannot set up the link ({' '.join(cmd)}): {r.stderr.strip()}")
        yield ns_env, ns_agents, dev_env
    finally:
        relay.kill()
        relay.wait()
        for ns in made:
            _sh("ip", "netns", "del", ns)


def start_nodes(ns_env: str, ns_agents: str, out: Path, method: str, episodes: int, seed: int,
                *extra: str) -> list[subprocess.Popen]:
    """The env server in ``ns_env`` listening on its link address, the agents in ``ns_agents``: by hand."""
    endpoint = f"tcp/{ENV_IP}:7447"
    common = ["--scenario", "3a5m", "--episodes", str(episodes), "--seed", str(seed), "--run-id", "faulty",
              "--out", str(out), *extra]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen(["ip", "netns", "exec", ns_env, sys.executable, "-m", "env_server", *common,
                               "--method", method, "--listen", endpoint], cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)]
    procs += [subprocess.Popen(["ip", "netns", "exec", ns_agents, sys.executable, "-m", "agent_node", "--agent", str(i),
                                "--method", method, *common, "--connect", endpoint],
                               cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True) for i in range(N)]
    return procs


def wait_all(procs: list[subprocess.Popen], timeout: float = 300.0) -> list[tuple[int, str]]:
    """Each node's (exit code, stderr); kills what outlives ``timeout``."""
    deadline, out = time.monotonic() + timeout, []
    for p in procs:
        try:
            _, err = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        out.append((p.returncode, err))
    return out


def _rate(out: Path) -> float:
    return json.loads((out / "env_results.json").read_text())["env_steps_per_s"]


@pytest.mark.slow
def test_a_lossy_delayed_reordering_link_gives_the_engine_episodes_and_message_counts(tmp_path):
    method, episodes, seed, switch = "kt-hybrid", 4, 3, 2  # experience sharing, then advice queries
    rates = {}
    for name, link in (("clean", {}), ("faulty", {"loss": 0.05, "delay_ms": 20, "jitter_ms": 5})):
        out = tmp_path / name
        with faulty_hosts(**link) as (ns_env, ns_agents, _):
            ends = wait_all(start_nodes(ns_env, ns_agents, out, method, episodes, seed, "--switch-episode", str(switch)))
        assert [c for c, _ in ends] == [0] * (N + 1), "\n".join(f"--- exit {c}\n{e[-2000:]}" for c, e in ends)
        assert_matches_engine(out, method, episodes, seed, switch)
        rates[name] = _rate(out)
    print(f"env-steps/s: clean link {rates['clean']:.1f}, 5 % loss + 20 +- 5 ms delay {rates['faulty']:.1f} "
          f"({rates['faulty'] / rates['clean']:.2f}x)")


@pytest.mark.slow
def test_the_link_down_for_3_s_mid_run_then_resume_ends_with_the_engine_episodes(tmp_path):
    method, episodes, seed = "metl-es", 6, 5
    out, ckpt = tmp_path / "run", tmp_path / "checkpoints"
    with faulty_hosts() as (ns_env, ns_agents, dev_env):
        procs = start_nodes(ns_env, ns_agents, out, method, episodes, seed, "--checkpoint-every", "1",
                            "--checkpoint-dir", str(ckpt))
        deadline = time.monotonic() + 240
        while not (ckpt / "ep00000002").exists():  # two episodes done and checkpointed
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "no checkpoint"
            time.sleep(0.1)
        assert _sh("ip", "-n", ns_env, "link", "set", dev_env, "down").returncode == 0
        time.sleep(3)
        assert _sh("ip", "-n", ns_env, "link", "set", dev_env, "up").returncode == 0
        ends = wait_all(procs)
        rode_through = all(c == 0 for c, _ in ends)
        if not rode_through:  # then it must say which agent it lost, and go on from the last checkpoint
            errors = "\n".join(e for _, e in ends)
            assert "agent_" in errors, errors
            done = max(int(d.name[2:]) for d in ckpt.iterdir() if d.name.startswith("ep"))
            ends = wait_all(start_nodes(ns_env, ns_agents, out, method, episodes, seed, "--checkpoint-dir", str(ckpt),
                                        "--resume-episode", str(done)))
            assert [c for c, _ in ends] == [0] * (N + 1), "\n".join(e[-2000:] for _, e in ends)
    print(f"link down 3 s: {'rode through' if rode_through else 'failed, then resumed'}")
    assert_matches_engine(out, method, episodes, seed)
