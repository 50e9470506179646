"""What a rule or schedule says about the TransferConfig fields it reads (agent_node/config.py)."""

from __future__ import annotations

from typing import Any


class OptionOwner:
    """``options``: fields that only apply to this rule or schedule (an error for a run with no method that has it,
    named by ``applies_to``); ``readings``: fields recorded under ``readings`` in every run's files (docs/spec.md
    section 6); ``parameters``: the other fields it reads (the paper's numbers, exposed as options); ``grows``: the
    transfer kinds a rule sends, each with the power of n its count per step grows with and where that comes from
    (``kth scale``'s predicted slopes)."""

    options: tuple[str, ...] = ()
    applies_to = ""
    readings: tuple[str, ...] = ()
    parameters: tuple[str, ...] = ()
    grows: dict[str, tuple[float, str]] = {}

    def reading_values(self, learner: Any, transfer: Any) -> dict:
        """The ``readings`` of a run, resolved."""
        return {name: getattr(transfer, name) for name in self.readings}
