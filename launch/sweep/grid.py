"""A grid of sweeps run side by side: each cell a normal, resumable sweep dir; one report over all.

Cells are independent sweeps (:func:`launch.sweep.runner.run_sweep`), at most as many at once as
the backend has CPUs, each split over ``cpus // running`` slices; one Ctrl-C lets every running
sweep finish its block and checkpoint. Running the grid again continues where it stopped (complete
cells are skipped). The report merges the seed ranges of each (scenario, reading, methods).
"""

from __future__ import annotations

import json
import queue
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from launch.sweep import metrics
from launch.sweep.backends import Backend
from launch.sweep.config import SweepConfig
from launch.sweep.runner import Interrupt, SweepDirError, holds_files, prepare_dir, run_sweep


@dataclass
class Cell:
    """One sweep of the grid: its config, its directory and its place in the report."""

    name: str  # the directory relative to the grid's --out
    scenario: str
    reading: str
    methods: str
    cfg: SweepConfig
    out: Path
    state: str = "new"  # "new", "resume" or "complete" once checked (see :func:`check_dirs`)
    error: str | None = field(default=None, compare=False)


def check_dirs(cells: list[Cell], force: bool) -> None:
    """Refuse two cells writing one dir, and a dir holding another sweep; set each cell's ``state``.

    Raises :class:`SweepDirError` (nothing is written).
    """
    seen: dict[Path, str] = {}
    for c in cells:
        key = c.out.resolve()
        if key in seen:
            raise SweepDirError(f"grid cells {seen[key]!r} and {c.name!r} would both write {c.out}")
        seen[key] = c.name
    for c in cells:
        cfg_file = c.out / "config.json"
        if force or not c.out.exists():
            c.state = "new"
        elif cfg_file.exists() and json.loads(cfg_file.read_text()).get("config") == c.cfg.to_json():
            c.state = "complete" if (c.out / "summary.json").exists() else "resume"
        elif cfg_file.exists():
            raise SweepDirError(f"{c.out} holds a different sweep than grid cell {c.name!r}; "
                                f"use another --out or --force")
        elif holds_files(c.out):
            raise SweepDirError(f"{c.out} is not empty and holds no sweep; use another --out or --force")


def run_grid(cells: list[Cell], backend: Backend, checkpoint_minutes: float = 10.0,
             progress: bool = True, tensorboard: Path | None = None) -> str:
    """Run every cell not complete; returns ``"complete"``, ``"stopped"`` (Ctrl-C) or ``"failed"``.

    A failed cell (its ``error`` set) does not stop the others. ``tensorboard``: each cell's scalars go to
    ``tensorboard/<cell name>/<method>`` (:mod:`launch.tensorboard_scalars`).
    """
    todo = [c for c in cells if c.state != "complete"]
    running = max(1, min(backend.cpus, len(todo)))
    work: queue.Queue[Cell] = queue.Queue()
    for c in todo:
        if c.state == "new":
            prepare_dir(c.out, c.cfg, force=True)
        work.put(c)
    done: list[Cell] = []

    def lane(position: int, interrupt: Interrupt) -> None:
        while not interrupt.requested:
            try:
                c = work.get_nowait()
            except queue.Empty:
                return
            workers = max(1, min(c.cfg.seeds, backend.cpus // running))
            try:
                result = run_sweep(c.out, c.cfg, checkpoint_minutes, progress, workers, 1, backend, interrupt,
                                   {"desc": c.name, "position": position, "leave": False},
                                   tensorboard=None if tensorboard is None else Path(tensorboard) / c.name)
            except Exception as err:  # noqa: BLE001 -- one failed cell is reported, the others go on
                c.error = f"{type(err).__name__}: {err}"
                tqdm.write(f"failed {c.name}: {c.error}", file=sys.stderr)
                continue
            if result.complete:
                c.state = "complete"
                done.append(c)
                rate = result.agent_steps / max(result.wall_s, 1e-9)
                tqdm.write(f"done {c.name}: {rate:.0f} agent-steps/s", file=sys.stderr)

    with Interrupt() as interrupt:
        lanes = [threading.Thread(target=lane, args=(i, interrupt), daemon=True) for i in range(running)]
        for t in lanes:
            t.start()
        for t in lanes:
            while t.is_alive():
                t.join(0.5)
    if any(c.error for c in cells):
        return "failed"
    return "complete" if all(c.state == "complete" for c in cells) else "stopped"


def grid_tables(cells: list[Cell]) -> dict[str, dict[str, dict[str, dict]]]:
    """reading -> scenario -> method -> summary entry, the seed ranges of each merged (complete cells)."""
    groups: dict[tuple[str, str, str], list[Cell]] = {}
    for c in cells:
        groups.setdefault((c.reading, c.scenario, c.methods), []).append(c)
    out: dict[str, dict[str, dict[str, dict]]] = {}
    for (reading, scenario, _), group in groups.items():
        table = pa.concat_tables([pq.read_table(c.out / "metrics.parquet") for c in group])
        out.setdefault(reading, {}).setdefault(scenario, {}).update(
            metrics.summarize(table, group[0].cfg.episodes))
    return out


def grid_report(cells: list[Cell]) -> str:
    """Markdown: one methods x scenarios table per reading (see ``kth report``)."""
    from launch.report.markdown import markdown_table

    parts = []
    for reading, table in grid_tables(cells).items():
        parts.append(f"## {reading}\n\n{markdown_table(table)}")
    return "\n\n".join(parts)
