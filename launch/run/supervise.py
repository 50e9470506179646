"""The children of a run: how they are described, watched and stopped."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from protocol.constants import EXIT_NODE_FAILED, EXIT_STOPPED


@dataclass
class Child:
    name: str
    cmd: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None

    @property
    def code(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None


def describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


def first_failed(env_child: Child, dead: list[Child]) -> Child:
    """The child that failed first: one killed by a signal or failing on its own comes before the env
    server aborting because of it (exit 3) and agents stopped by the env server (exit 4)."""

    def rank(c: Child) -> int:
        if c.code < 0:
            return 0
        if c is env_child:
            return 2 if c.code == EXIT_NODE_FAILED else 1
        return 3 if c.code == EXIT_STOPPED else 1

    return min(dead, key=rank)


def failure_text(first: Child, dead: list[Child]) -> str:
    """What happened to ``first`` (with its log tail), and to the others that died with it."""
    others = [c for c in dead if c is not first]
    text = f"{first.name} (pid {first.proc.pid}) {describe_exit(first.code)}; log {first.log_path}:\n{tail(first.log_path)}"
    if others:
        text += "\n  also " + ", ".join(f"{c.name} {describe_exit(c.code)}" for c in others)
    return text


def wait_agents(agents: list[Child], timeout: float = 30.0) -> tuple[str, str] | None:
    """Wait for the agents to exit after the run's end: None, or (why, who) for the first that fails."""
    deadline = time.monotonic() + timeout
    for c in agents:
        try:
            code = c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            return f"{c.name} (pid {c.proc.pid}) did not exit within {timeout:g} s of the run's end; log {c.log_path}", c.name
        if code != 0:
            return f"{c.name} (pid {c.proc.pid}) {describe_exit(code)}; log {c.log_path}:\n{tail(c.log_path)}", c.name
    return None


def stop_all(children: list[Child]) -> None:
    """SIGTERM every child still running (its own process group), then SIGKILL after a grace period."""
    alive = [c for c in children if c.proc is not None and c.proc.poll() is None]
    for c in alive:
        try:
            os.killpg(c.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + 5.0
    for c in alive:
        try:
            c.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                c.proc.wait(10.0)
            except subprocess.TimeoutExpired:  # stuck in the kernel (e.g. a hung disk): report, do not hang
                print(f"kth run: {c.name} (pid {c.proc.pid}) did not die within 10 s of SIGKILL", file=sys.stderr)
