"""Counters every node keeps: messages by type and direction, rejected messages, its memory peak."""

from __future__ import annotations

import logging
import os
import resource
from collections import Counter
from pathlib import Path

from protocol import messages as m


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

    def parse(self, kind: type, payload: bytes, ctx, key: str):
        """``payload`` decoded as message type ``kind`` (:func:`protocol.messages.decode`), or None when it does
        not decode: then rejected and counted here (``rx`` is the caller's, once it accepts the message)."""
        try:
            return m.decode(payload, ctx, kind)
        except m.MessageError as exc:
            self.reject(kind.TYPE, f"{exc} on {key}")
            return None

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
    """This process's peak resident set size in KiB: ``VmHWM`` of /proc/self/status, else ``ru_maxrss``.

    ``VmHWM`` where there is one (Linux): ``ru_maxrss`` survives fork and exec, so a node started by a
    launcher of 150 MiB would report at least 150 MiB, whatever it used itself.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def cpu_s() -> float:
    """User + system CPU seconds of this process so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cpu_s_of(pids: list[int]) -> float:
    """User + system CPU seconds so far of the live processes ``pids`` (Linux ``/proc/<pid>/stat``)."""
    ticks = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks += int(fields[11]) + int(fields[12])  # utime, stime: fields 14 and 15 of stat
    return ticks / os.sysconf("SC_CLK_TCK")


_PROC_STAT_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def host_cpu_ticks() -> dict[str, int]:
    """The machine's CPU time counters over all cores (the ``cpu`` line of ``/proc/stat``), in clock ticks."""
    line = Path("/proc/stat").read_text().splitlines()[0].split()
    return dict(zip(_PROC_STAT_FIELDS, map(int, line[1 : 1 + len(_PROC_STAT_FIELDS)])))


def steal_share(before: dict[str, int], after: dict[str, int]) -> float:
    """The share of CPU time between two :func:`host_cpu_ticks` that the hypervisor gave to others (steal)."""
    d = {k: after[k] - before[k] for k in _PROC_STAT_FIELDS}
    total = sum(d.values())
    return d["steal"] / total if total > 0 else 0.0


def idle_share(before: dict[str, int], after: dict[str, int]) -> float:
    """The share of CPU time between two :func:`host_cpu_ticks` that no process used (idle and iowait)."""
    d = {k: after[k] - before[k] for k in _PROC_STAT_FIELDS}
    total = sum(d.values())
    return (d["idle"] + d["iowait"]) / total if total > 0 else 0.0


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
