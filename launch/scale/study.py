"""The scaling study's plan: which sweeps, which real runs, where their files go, and which of them are done.

One field and mine count for every n (a scenario with ``n_agents`` overridden). Per (n, method) one sweep of
``seeds`` seeds batched, ``schedule`` episodes (the exploration schedule and KT-Hybrid's default switch span
them), stopped after the last stage (``--until-episode``), keeping the learners' state at every stage
(``--keep-checkpoints-at``). Per (n, method, stage, seed) one real run ``kth run --from-sweep`` of
``episodes`` episodes from that state. Every piece is a directory of its own and is skipped when it is
complete, so the study goes on where it stopped.

Layout of ``--out``::

    sweeps/n<n>-<method>/                      kth sweep directories
    runs/n<n>-<method>/ep<K>-s<seed>/          kth run directories (record/, summary.json, sockets/)
    engine/n<n>-<method>-ep<K>.json            engine-counted windows (every seed), from the same state
    scale.json, scale.md, scale.png            the results
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Study:
    """Everything that fixes the study's numbers (saved as ``study.json``)."""

    scenario: str
    ns: tuple[int, ...]
    engine_ns: tuple[int, ...]  # counted by the engine only (no real runs)
    methods: tuple[str, ...]
    stages: tuple[int, ...]  # percent of the schedule
    schedule: int  # N, the sweeps' episodes
    seeds: int
    seed: int
    episodes: int  # M, per real run and engine window
    block: int
    reading_set: str = "reference"  # kth sweep --reading-set (the real runs take the sweep's)
    switch_episode: int | str | None = None  # kth sweep --switch-episode (None: its default), the runs take the sweep's

    @property
    def starts(self) -> dict[int, int]:
        """Stage percent -> first episode K (a multiple of ``block``)."""
        return {p: (self.schedule * p // 100) // self.block * self.block for p in self.stages}

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seed, self.seed + self.seeds))

    def switch_episode_of(self, method: str) -> int | str | None:
        """``switch_episode`` for ``method``'s sweep: the study's, for a method with a phase switch; None else."""
        from agent_node.methods import switching_methods

        return self.switch_episode if switching_methods([method]) else None

    def to_json(self) -> dict:
        return asdict(self)


def sweep_dir(out: Path, n: int, method: str) -> Path:
    return Path(out) / "sweeps" / f"n{n}-{method}"


def run_dir(out: Path, n: int, method: str, k: int, seed: int) -> Path:
    return Path(out) / "runs" / f"n{n}-{method}" / f"ep{k}-s{seed}"


def engine_file(out: Path, n: int, method: str, k: int) -> Path:
    return Path(out) / "engine" / f"n{n}-{method}-ep{k}.json"


def sweep_command(study: Study, out: Path, n: int, method: str) -> list[str]:
    """The ``kth sweep`` of (n, method): new, or ``--resume`` of the one begun."""
    d = sweep_dir(out, n, method)
    last = max(study.starts.values())
    head = [sys.executable, "-m", "launch", "sweep"]
    if (d / "config.json").is_file():
        return head + ["--resume", str(d), "--workers", "1", "--until-episode", str(last), "--no-progress"]
    return head + ["--scenario", study.scenario, "--n-agents", str(n), "--methods", method, "--seeds",
                   str(study.seeds), "--seed", str(study.seed), "--episodes", str(study.schedule), "--block",
                   str(study.block), "--reading-set", study.reading_set, "--keep-checkpoints-at", ",".join(map(str, sorted(study.starts.values()))),
                   *(["--switch-episode", str(study.switch_episode_of(method))]
                     if study.switch_episode_of(method) is not None else []),
                   "--until-episode", str(last), "--workers", "1", "--out", str(d), "--no-progress"]


def sweep_done(study: Study, out: Path, n: int, method: str) -> bool:
    """The sweep kept the state of every stage."""
    from launch.sweep.runner import kept_checkpoint

    return all(kept_checkpoint(sweep_dir(out, n, method), method, k).is_file() for k in study.starts.values())


def stage_ready(out: Path, n: int, method: str, k: int) -> bool:
    """The sweep kept the state before episode ``k``."""
    from launch.sweep.runner import kept_checkpoint

    return kept_checkpoint(sweep_dir(out, n, method), method, k).is_file()


def run_command(study: Study, out: Path, n: int, method: str, k: int, seed: int) -> list[str]:
    return [sys.executable, "-m", "launch.run", "--from-sweep", str(sweep_dir(out, n, method)), "--method", method,
            "--seed", str(seed), "--at-episode", str(k), "--episodes", str(study.episodes),
            "--out", str(run_dir(out, n, method, k, seed)), "--force", "--no-progress"]


def run_done(out: Path, n: int, method: str, k: int, seed: int, episodes: int) -> bool:
    """The run directory holds this finished run with a complete record."""
    from protocol.recording import RecordError, open_record

    d = run_dir(out, n, method, k, seed)
    try:
        s = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    if not s.get("ok") or (s.get("method"), s.get("seed"), s.get("first_episode"), s.get("episodes")) != (
            method, seed, k, episodes):
        return False
    try:
        return open_record(d / "record").complete
    except RecordError:
        return False


def root() -> Path:
    """The project root (the children's working directory)."""
    return _ROOT
