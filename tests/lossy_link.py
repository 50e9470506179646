"""A faulty network link between two network namespaces, in user space (for kernels without ``sch_netem``).

Two TUN devices, one moved into each namespace, and this relay between them: every IP packet is
dropped with probability ``loss``, else delivered after ``delay`` plus a uniform jitter in
``[-jitter, +jitter]``, so packets sent closer together than the jitter overtake each other
(reordering), as ``tc qdisc ... netem loss 5% delay 20ms 5ms`` does. A device set down
(``ip link set ... down``) cuts the link. Run as root: ``python tests/lossy_link.py A B --loss 0.05
--delay-ms 20 --jitter-ms 5``; it prints ``ready`` once both devices exist (then move them).
"""

from __future__ import annotations

import argparse
import fcntl
import heapq
import os
import random
import selectors
import struct
import sys
import time

_TUNSETIFF, _IFF_TUN, _IFF_NO_PI = 0x400454CA, 0x0001, 0x1000


def open_tun(name: str) -> int:
    """A file descriptor of the (new) TUN device ``name``: IP packets, no extra header."""
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", name.encode(), _IFF_TUN | _IFF_NO_PI))
    return fd


def relay(a: int, b: int, loss: float, delay: float, jitter: float, rng: random.Random) -> None:
    """Forward packets a -> b and b -> a through the impairments, forever."""
    sel = selectors.DefaultSelector()
    sel.register(a, selectors.EVENT_READ, b)
    sel.register(b, selectors.EVENT_READ, a)
    due: list[tuple[float, int, int, bytes]] = []
    seq = 0
    while True:
        timeout = max(0.0, due[0][0] - time.monotonic()) if due else None
        for key, _ in sel.select(timeout):
            try:
                packet = os.read(key.fd, 65536)
            except (BlockingIOError, OSError):
                continue
            if rng.random() >= loss:
                seq += 1
                heapq.heappush(due, (time.monotonic() + max(0.0, delay + rng.uniform(-jitter, jitter)),
                                     seq, key.data, packet))
        now = time.monotonic()
        while due and due[0][0] <= now:
            _, _, out, packet = heapq.heappop(due)
            try:
                os.write(out, packet)
            except OSError:
                pass  # the device is down: the packet is lost


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--loss", type=float, default=0.0)
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--jitter-ms", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    a, b = open_tun(args.a), open_tun(args.b)
    print("ready", flush=True)
    relay(a, b, args.loss, args.delay_ms / 1000, args.jitter_ms / 1000, random.Random(args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
