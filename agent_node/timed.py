"""A learner whose calls are timed in CPU time: the learner's own compute, reported apart in ``learner_s``."""

from __future__ import annotations

import time
from typing import Any

#: The calls of a step (docs/spec.md section 4): timed. Anything else (state_dict, successes, ...) passes through.
TIMED_CALLS = frozenset({"start_episode", "decide", "ask", "answer", "adopt", "share", "end_step", "q_values"})


class TimedLearner:
    """``learner`` with the main thread's CPU time inside :data:`TIMED_CALLS` summed in ``counters.learner_s``
    (thread CPU time: not inflated when the process waits for a core)."""

    def __init__(self, learner: Any, counters: Any) -> None:
        self._learner, self._counters = learner, counters

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._learner, name)
        if name not in TIMED_CALLS:
            return attr

        counters = self._counters

        def timed(*args, **kwargs):
            t = time.thread_time()
            try:
                return attr(*args, **kwargs)
            finally:
                counters.learner_s += time.thread_time() - t

        setattr(self, name, timed)  # found in the instance from now on: one wrapper per call name, not per call
        return timed
