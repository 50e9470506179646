"""Progress of a run as the env server reports it: a tqdm bar on a terminal, lines otherwise."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from env_server.mnt_core import Outcome
from protocol import messages as m


def line_mark(k: int, total: int) -> int:
    """The episode count at the k-th tenth of ``total`` (ceil(k * total / 10), in integers: no drift)."""
    return -(-k * total // 10)


class Progress:
    """A tqdm bar on a terminal, a line at each 10 % of the episodes otherwise (at episode
    ceil(k * total / 10), k = 1 .. 10; fewer lines when ``total`` < 10, one per episode)."""

    def __init__(self, total: int, enabled: bool, initial: int = 0) -> None:
        self.total, self.enabled = total, enabled
        self.bar = None
        self.done = initial
        self.success: list[float] = []
        self._k = 1  # the next line is at line_mark(self._k, total)
        while self._k <= 10 and line_mark(self._k, total) <= initial:
            self._k += 1
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="ep", desc="kth run", dynamic_ncols=True)

    def update(self, p: m.Progress) -> None:
        self.done = p.episode + 1
        self.success.append(float((p.outcomes == Outcome.TARGET).mean()))
        recent = float(np.mean(self.success[-100:]))
        if self.bar is not None:
            self.bar.update(self.done - self.bar.n)
            self.bar.set_postfix(success=f"{recent:.2f}", steps_s=f"{p.env_steps / max(p.elapsed_s, 1e-9):.0f}")
        elif self.enabled and self._k <= 10 and self.done >= line_mark(self._k, self.total):
            print(f"kth run: episode {self.done}/{self.total}, success (last 100) {recent:.2f}", file=sys.stderr)
            while self._k <= 10 and line_mark(self._k, self.total) <= self.done:
                self._k += 1

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class RunScalars:
    """``kth run --tensorboard DIR``: TensorBoard scalars in ``DIR/<method>`` (:mod:`launch.tensorboard_scalars`).

    Each block's success is written as its last episode's progress message arrives (not that of a block this
    invocation did not see whole, one a resume began inside). The transfer messages and deliveries per block
    and the greedy evaluation come at the run's end, from ``metrics.parquet`` and ``eval.parquet``: the agents
    count their messages and report them when they finish. Blocks are numbered from ``first``, the run's first
    episode, as in ``metrics.parquet``; ``start`` is the first episode this invocation plays. An earlier
    invocation's point of the block ``start`` falls inside stays (the same episodes: it is not written again).
    """

    def __init__(self, logdir: Path, method: str, first: int, block: int, end: int, start: int) -> None:
        from launch.tensorboard_scalars import Scalars

        inside = first + (start - first) // block * block
        kept = start if inside == start else min(inside + block, end)
        self.scalars = Scalars(Path(logdir) / method, kept)
        self.first, self.block, self.end = first, block, end
        self._rates: dict[int, list[float]] = {}

    def update(self, p: m.Progress) -> None:
        b = (p.episode - self.first) // self.block
        rates = self._rates.setdefault(b, [])
        rates.append(float((p.outcomes == Outcome.TARGET).mean()))
        start, stop = self.first + b * self.block, min(self.first + (b + 1) * self.block, self.end)
        if p.episode + 1 == stop and len(rates) == stop - start:
            self.scalars.add("success", float(np.mean(rates)), stop)

    def finish(self, out: Path) -> None:
        """The messages and deliveries per block from the run's ``metrics.parquet``, and its greedy evaluation."""
        import pyarrow.parquet as pq

        self.scalars.blocks(pq.read_table(Path(out) / "metrics.parquet"), ("messages", "deliveries"))
        if (Path(out) / "eval.parquet").exists():
            self.scalars.evals(pq.read_table(Path(out) / "eval.parquet"))

    def close(self) -> None:
        self.scalars.close()
