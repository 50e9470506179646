"""A real two-node Ray cluster on this machine (tests, ``kth bench grid``): a head and a second node, each `ray start --block`.

Each node runs in its own session (``start_new_session``), so its raylet, workers and helpers are
found by session id and ended without touching any other Ray of the user (``ray stop`` would end
them all). Token authentication with a token file of the test; no dashboard, no usage reporting;
the Ray backend's health checks (a lost node is marked dead within seconds).
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

from launch.sweep.backends.ray import HEALTH_CHECKS
from protocol.session import free_port

RAY = str(Path(sys.executable).with_name("ray"))


def session_pids(sid: int) -> list[int]:
    """Live (not zombie) processes whose session id is ``sid`` (fields 3 and 6 of /proc/PID/stat)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z" and int(fields[3]) == sid:
                pids.append(int(entry.name))
    return pids


def rss_mib(pids: list[int]) -> float:
    """Summed resident memory of ``pids`` in MiB."""
    total = 0
    for pid in pids:
        try:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024


class TwoNodeCluster:
    """Head ``head`` and node ``node2`` on 127.0.0.1, one CPU each and a custom resource named after each."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = Path(tmp)
        token = self.tmp / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        # Ray runs its workers at niceness 15 by default; 0 puts the actors on a par with local worker processes.
        self.env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token",
                    "RAY_AUTH_TOKEN_PATH": str(token), "RAY_worker_niceness": "0",
                    **{f"RAY_{k}": str(v) for k, v in HEALTH_CHECKS.items()}}
        self.env.pop("RAY_AUTH_TOKEN", None)
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.nodes: dict[str, subprocess.Popen] = {}

    def start(self, timeout: float = 120.0) -> "TwoNodeCluster":
        """Start the head, then node2; returns when both have started (RuntimeError with the log if not)."""
        self._start("head", ["--head", "--port", str(self.port), "--include-dashboard=false"], timeout)
        self._start("node2", ["--address", self.address], timeout)
        return self

    def _start(self, name: str, args: list[str], timeout: float) -> None:
        log = open(self.tmp / f"{name}.log", "w")
        self.nodes[name] = subprocess.Popen(
            [RAY, "start", "--block", *args, "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
             "--disable-usage-stats", "--temp-dir", str(self.tmp / name), "--resources", f'{{"kth_{name}": 1}}'],
            env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        while "Ray runtime started" not in (self.tmp / f"{name}.log").read_text():
            if self.nodes[name].poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ray node {name} did not start:\n" + (self.tmp / f"{name}.log").read_text())
            time.sleep(0.3)

    def pids(self, name: str) -> list[int]:
        """Every process of node ``name`` (the `ray start` process, raylet, workers, helpers)."""
        return session_pids(self.nodes[name].pid)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to every process of node ``name``."""
        for pid in self.pids(name):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass

    def stop(self) -> None:
        """End both nodes: SIGTERM, then SIGKILL what is left after 10 s."""
        for name in reversed(list(self.nodes)):
            self.kill(name, signal.SIGTERM)
        deadline = time.monotonic() + 10
        while any(self.pids(n) for n in self.nodes) and time.monotonic() < deadline:
            time.sleep(0.3)
        for name in self.nodes:
            self.kill(name)
            self.nodes[name].wait(timeout=10)
