"""How far this host's cores scale: a CPU-bound loop in one process against the same loop in N at once.

A VM's vCPUs need not be free cores: the hypervisor may run two of them on one physical core's hyperthreads or
give their time to other guests, and how much of that it does drifts over seconds. A pure-Python integer loop in
N spawned processes shares no memory and no pipe traffic, and waits for its slowest process once a turn as a
sweep's workers wait once a block; so its rate over the one-process rate, taken in the same turns as the sweep
engines (:func:`launch.bench.sweep_throughput.turns_rate`), is what the host gave N processes of equal work in
those turns: the reference for an N-worker engine's speed-up. A reference, not a bound: the loop and the engines
run in different seconds of each turn, and the host's speed drifts between them.
"""

from __future__ import annotations

import multiprocessing as mp

#: Loop iterations of one unit of work (~10 ms of one core of the 2026 development hosts).
UNIT_ITERATIONS = 60_000


def spin(units: int) -> int:
    """``units`` units of a CPU-bound loop; its result (so no interpreter can skip it)."""
    x = 0
    for i in range(units * UNIT_ITERATIONS):
        x += i * i
    return x


def _spinner(conn) -> None:
    """Spin the units asked for and answer b"." each time, until the pipe closes or says 0."""
    while (units := int(conn.recv_bytes())) > 0:
        spin(units)
        conn.send_bytes(b".")


class Spinners:
    """``n`` processes that each spin the same units at every :meth:`run` (the parent waits for all)."""

    def __init__(self, n: int) -> None:
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        for i in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_spinner, args=(child,), name=f"kth-spin-{i}", daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    def run(self, units: int) -> int:
        """Every process spins ``units`` units at once; the units done by all of them."""
        for c in self._conns:
            c.send_bytes(b"%d" % units)
        for c in self._conns:
            if c.recv_bytes() != b".":
                raise RuntimeError("a spinner answered out of turn")
        return units * len(self._conns)

    def pids(self) -> list[int]:
        """The processes' ids (for their CPU counters)."""
        return [p.pid for p in self._procs]

    def close(self) -> None:
        """End the processes."""
        for c, p in zip(self._conns, self._procs):
            try:
                c.send_bytes(b"0")
            except OSError:
                pass
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
            c.close()
