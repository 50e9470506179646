"""How transfer messages are counted (docs/spec.md section 4), shared by both runtimes."""

from __future__ import annotations

from protocol.constants import TRANSFER_KINDS


def receivers(kind: str, n_agents: int) -> int:
    """Deliveries of one message of ``kind``: a broadcast or a query reaches the n - 1 others, a reply one."""
    if kind not in TRANSFER_KINDS:
        raise ValueError(f"unknown transfer kind {kind!r}")
    return 1 if kind == "advice_reply" else n_agents - 1
