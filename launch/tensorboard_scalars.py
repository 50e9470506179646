"""Live TensorBoard scalars (``--tensorboard DIR`` of ``kth sweep``, ``kth grid`` and ``kth run``).

One TensorBoard run (a directory of event files) per curve: ``DIR/<method>`` for a sweep or a run,
``DIR/<cell>/<method>`` for a grid (``<cell>`` is the cell's dir, reading included), so that
``tensorboard --logdir DIR`` draws the methods and readings side by side. Every run has the same tags,
at the step of the training episodes played so far:

* ``success``: the success rate over the block (its agent-episodes), mean over seeds;
* ``messages_per_episode/<kind>``: transfer messages per episode by kind, mean over seeds;
* ``deliveries_per_episode``: messages received per episode, mean over seeds;
* ``greedy/success``: the greedy evaluation's success rate, mean over seeds (with ``--eval-every``).

The writer is tensorboardX (the ``tensorboard`` extra): it writes the event files alone, without the
TensorBoard server or torch; ``tensorboard`` itself is needed only to look at them.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agent_node.accounting import TRANSFER_KINDS

#: The one-line error of ``--tensorboard`` without its writer installed.
MISSING = "--tensorboard needs tensorboardX: pip install 'kth[tensorboard]' (or -e '.[tensorboard]' in a clone)"

#: Tags of the block scalars (field -> tags), in the order written.
BLOCK_TAGS = {"success": ("success",),
              "messages": tuple(f"messages_per_episode/{k}" for k in TRANSFER_KINDS),
              "deliveries": ("deliveries_per_episode",)}
EVAL_TAG = "greedy/success"


def check_writer() -> None:
    """Raise ValueError with :data:`MISSING` when tensorboardX cannot be imported."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        raise ValueError(MISSING) from None


class Scalars:
    """The event files of one TensorBoard run; a point reaches the file within a second (TensorBoard shows it then).

    ``kept``: the last step whose points an earlier invocation wrote in this run stay. TensorBoard's reader
    drops those at later steps (a restart marker at ``kept + 1``), so a resumed sweep or run, or one started
    again with ``--force``, draws each block once.
    """

    def __init__(self, logdir: Path, kept: int) -> None:
        check_writer()
        from tensorboardX import SummaryWriter

        # the file's name has the second it was made in; the suffix keeps two of one second apart, in order
        self._writer = SummaryWriter(logdir=str(logdir), purge_step=kept + 1, flush_secs=1,
                                     filename_suffix=f".{time.time_ns()}")

    def add(self, tag: str, value: float, step: int) -> None:
        """One scalar."""
        self._writer.add_scalar(tag, float(value), int(step))

    def blocks(self, table, fields=tuple(BLOCK_TAGS)) -> None:
        """The block rows of ``table`` (the columns of :data:`launch.sweep.metrics.SCHEMA`, one row per seed and
        block): per block its ``fields`` (keys of :data:`BLOCK_TAGS`), mean over seeds, at the block's end."""
        cols = table.to_pydict()
        end = np.asarray(cols["episode_start"]) + np.asarray(cols["episodes"])
        per_episode = lambda k: np.asarray(cols[k], np.float64) / np.asarray(cols["episodes"])  # noqa: E731
        values = {"success": np.asarray(cols["success"], np.float64),
                  **{tag: per_episode(k) for tag, k in zip(BLOCK_TAGS["messages"], TRANSFER_KINDS)},
                  "deliveries_per_episode": per_episode("deliveries")}
        for step in np.unique(end):
            rows = end == step
            for tag in (t for f in fields for t in BLOCK_TAGS[f]):
                self._writer.add_scalar(tag, float(values[tag][rows].mean()), int(step))

    def evals(self, table) -> None:
        """The greedy evaluation rows of ``table`` (:data:`launch.sweep.metrics.EVAL_SCHEMA`): per point the mean
        over seeds, at the training episodes played before it."""
        after = np.asarray(table["after_episodes"])
        success = np.asarray(table["eval_success"], np.float64)
        for step in np.unique(after):
            self._writer.add_scalar(EVAL_TAG, float(success[after == step].mean()), int(step))

    def close(self) -> None:
        """Write what is pending and close the file."""
        self._writer.close()

