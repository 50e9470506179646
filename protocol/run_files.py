"""Files a run writes: atomic writes (JSON, checkpoints) and the checkpoint layout ``kth run --resume`` reads.

A run's checkpoints live in ``<out>/checkpoints/ep<NNNNNNNN>/<node>.<ext>``, one generation per
checkpointed episode count (``ep00000100`` holds the state after episodes 0..99). Every file is
written to a temporary name, flushed to disk and renamed, so a reader never sees half a file. A
generation is complete when every node of the run has written its file; each node keeps its
own last two generations, which always leaves one complete generation behind a node that died
while writing (the nodes of a lockstep run are never more than one generation apart).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Callable, Iterable

KEEP_GENERATIONS = 2
ENV_PROCESS = "env_server"  # the env server's process name: its log, record and checkpoint file names
CHECKPOINT_EXT = "npz"  # every node's checkpoint file: plain numpy arrays (protocol/checkpoint.py)
_GENERATION = re.compile(r"^ep(\d{8})$")


def generation_dir(root: Path, episodes_done: int) -> Path:
    """The directory of the checkpoint taken after ``episodes_done`` episodes."""
    return Path(root) / f"ep{episodes_done:08d}"


def generations(root: Path) -> list[int]:
    """Episode counts of the generations under ``root``, ascending."""
    if not Path(root).is_dir():
        return []
    found = (_GENERATION.match(p.name) for p in Path(root).iterdir() if p.is_dir())
    return sorted(int(m.group(1)) for m in found if m)


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` and rename ``tmp`` to ``path`` once it is on disk."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON via a temporary file and a rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def node_file(root: Path, episodes_done: int, node: str, ext: str) -> Path:
    """``<root>/ep<episodes_done>/<node>.<ext>``."""
    return generation_dir(root, episodes_done) / f"{node}.{ext}"


def checkpoint_files(agent_names: Iterable[str]) -> list[str]:
    """The file names one generation holds when it is complete: the env server's and every agent's."""
    return [f"{name}.{CHECKPOINT_EXT}" for name in (ENV_PROCESS, *agent_names)]


def prune(root: Path, node: str, ext: str, keep: int = KEEP_GENERATIONS) -> None:
    """Delete ``node``'s files but its last ``keep`` generations, and generation dirs left empty."""
    mine = [e for e in generations(root) if node_file(root, e, node, ext).exists()]
    for e in mine[:-keep]:
        node_file(root, e, node, ext).unlink(missing_ok=True)
        try:  # the other nodes prune at the same time: rmdir removes the directory only once it is empty
            generation_dir(root, e).rmdir()
        except OSError:
            pass


def latest_complete(root: Path, files: Iterable[str]) -> int | None:
    """The largest episode count whose generation holds every one of ``files``, or None."""
    files = list(files)
    for e in reversed(generations(root)):
        if all((generation_dir(root, e) / f).exists() for f in files):
            return e
    return None


def check_checkpoint_config(every: int | None, root: Path | None, resume: int, episodes: int) -> None:
    """The checkpoint options of a node: ValueError when they do not fit together."""
    if every is not None and every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {every}")
    if (every is not None or resume) and root is None:
        raise ValueError("--checkpoint-every and --resume-episode need --checkpoint-dir")
    if not 0 <= resume < episodes:
        raise ValueError(f"--resume-episode must be in 0..{episodes - 1}, got {resume}")


def checkpoint_due(every: int | None, episodes_done: int, episodes: int) -> bool:
    """A checkpoint is written after every ``every``-th episode, but not after the last (the results are)."""
    return every is not None and episodes_done % every == 0 and episodes_done < episodes
