"""Progress of a run as the env server reports it: a tqdm bar on a terminal, lines otherwise."""

from __future__ import annotations

import sys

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
