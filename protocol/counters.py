"""Counters every node keeps: messages by type and direction, rejected messages, its memory peak."""

from __future__ import annotations

import logging
import resource
from collections import Counter


class Traffic:
    """Messages sent (``tx``) and received (``rx``) by message type; rejected ones by type, logged once per type."""

    def __init__(self, log: logging.Logger) -> None:
        self.log = log
        self.tx: Counter[str] = Counter()
        self.rx: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()

    def reject(self, kind: str, reason: str) -> None:
        """Count a dropped message of type ``kind``; the first of each type is logged with its reason."""
        if not self.rejected[kind]:
            self.log.warning("rejected a %r message (%s); further rejected %r messages are counted, not logged",
                             kind, reason, kind)
        self.rejected[kind] += 1

    def state(self) -> dict[str, dict[str, int]]:
        """The counters as plain dicts (for a checkpoint)."""
        return {"tx": dict(self.tx), "rx": dict(self.rx), "rejected": dict(self.rejected)}

    def restore(self, state: dict[str, dict[str, int]]) -> None:
        """Add the counters of :meth:`state` (a resumed node goes on counting from them)."""
        for name in ("tx", "rx", "rejected"):
            getattr(self, name).update(state[name])

    def counts(self) -> dict[str, int]:
        """``<type>_tx`` and ``<type>_rx`` counts, for reports."""
        out = {f"{k}_tx": v for k, v in sorted(self.tx.items())}
        out |= {f"{k}_rx": v for k, v in sorted(self.rx.items())}
        return out


def peak_rss_kib() -> int:
    """This process's peak resident set size in KiB (Linux ``ru_maxrss``)."""
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def cpu_s() -> float:
    """User + system CPU seconds of this process so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def node_logger(name: str) -> logging.Logger:
    """A logger writing ``time name level message`` lines to stderr (the launcher keeps them in the run dir)."""
    log = logging.getLogger(f"kth.{name}")
    if not log.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter(f"%(asctime)s {name} %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False
    return log
