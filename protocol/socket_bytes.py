"""The bytes this process's TCP sockets sent and received, as the kernel counts them (``TCP_INFO``).

Zenoh's sockets live inside its Rust runtime, out of Python's reach, but they are file descriptors of
this process: :class:`SocketBytes` walks ``/proc/self/fd``, takes every TCP socket by a duplicate of its
descriptor (closing the duplicate leaves the connection alone) and reads ``struct tcp_info``
(``linux/tcp.h``): ``tcpi_bytes_acked`` (payload bytes sent and acknowledged by the peer, RFC 4898
``HCThruOctetsAcked``, one more for the SYN on an accepted connection) and ``tcpi_bytes_received`` (payload
bytes received, ``HCThruOctetsReceived``), Linux >= 4.1. These are TCP payload bytes: everything Zenoh
writes (its framing, batching, keep-alives, the session handshake) but not the TCP/IP headers.
:class:`SocketBytes` keeps each connection's latest reading, so a connection that closed after a sample
keeps what it carried up to that sample.
"""

from __future__ import annotations

import os
import socket
import struct
from pathlib import Path

from protocol.run_files import write_json

_TCP_INFO_LEN = 144  # through tcpi_segs_in; the kernel fills what it has
_ACKED_RECEIVED_SEGS = struct.Struct("=QQII")  # tcpi_bytes_acked, tcpi_bytes_received, tcpi_segs_out, tcpi_segs_in
_OFFSET = 120  # of tcpi_bytes_acked in struct tcp_info
SOCKETS_DIR = "sockets"  # <out>/sockets/<node>.json


class SocketBytes:
    """The kernel's byte counts of this process's connected TCP sockets, summed over every connection seen.

    :meth:`sample` reads every socket now and keeps each connection's latest counts (by socket inode), so a
    connection that closes after a sample keeps what it carried up to it: a node samples after every episode
    and once more just before it closes its session, since the peers of a router may leave first.
    """

    FIELDS = ("sent", "received", "segments_out", "segments_in")

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, int, int, int]] = {}

    def sample(self) -> None:
        """Read every connected TCP socket of this process now (nothing where /proc or TCP_INFO is missing)."""
        try:
            fds = os.listdir("/proc/self/fd")
        except OSError:
            return
        for fd in fds:
            try:
                link = os.readlink(f"/proc/self/fd/{fd}")
                if not link.startswith("socket:"):
                    continue
                s = socket.socket(fileno=os.dup(int(fd)))
            except (OSError, ValueError):
                continue
            with s:
                if s.type != socket.SOCK_STREAM or s.family not in (socket.AF_INET, socket.AF_INET6):
                    continue
                try:
                    info = s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, _TCP_INFO_LEN)
                except OSError:
                    continue
            if len(info) >= _OFFSET + _ACKED_RECEIVED_SEGS.size:
                counts = _ACKED_RECEIVED_SEGS.unpack_from(info, _OFFSET)
                if counts[0] or counts[1]:  # a listening socket, or one that never carried data, is left out
                    self._last[link] = counts

    def totals(self) -> dict[str, int]:
        """``sent``, ``received``, ``segments_out``, ``segments_in`` summed over the connections, and ``connections``."""
        out = {k: sum(c[i] for c in self._last.values()) for i, k in enumerate(self.FIELDS)}
        return out | {"connections": len(self._last)}

    def write(self, out: Path | None, node: str) -> None:
        """Sample once more and write ``<out>/sockets/<node>.json`` (nothing without ``out``)."""
        if out is not None:
            self.sample()
            (Path(out) / SOCKETS_DIR).mkdir(parents=True, exist_ok=True)
            write_json(Path(out) / SOCKETS_DIR / f"{node}.json", self.totals())


def read_tcp_bytes(run_dir: Path) -> dict[str, dict[str, int]]:
    """Every process's file in ``<run_dir>/sockets/``, by process name, plus ``total`` (empty when none)."""
    import json

    d = Path(run_dir) / SOCKETS_DIR
    per = {p.stem: json.loads(p.read_text()) for p in sorted(d.glob("*.json"))} if d.is_dir() else {}
    if per:
        per["total"] = {k: sum(v[k] for v in per.values()) for k in next(iter(per.values()))}
    return per
