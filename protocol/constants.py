"""Constants every part of a run agrees on: actions, outcomes, transfer kinds, message types, exit codes."""

from __future__ import annotations

from enum import IntEnum

#: Actions 0..4: turn (a - 2) * 45 degrees, then move one cell (docs/spec.md section 1).
N_ACTIONS = 5


class Outcome(IntEnum):
    """An agent's status; every value but ACTIVE ends its episode."""

    ACTIVE = 0
    TARGET = 1
    MINE = 2
    COLLISION = 3
    TIMEOUT = 4


N_OUTCOMES = len(Outcome)
#: Outcomes that end an agent's episode without a bootstrap (a time-out bootstraps).
TERMINAL_OUTCOMES = (int(Outcome.TARGET), int(Outcome.MINE), int(Outcome.COLLISION))

#: The three kinds of transfer message, in the order of every counter (docs/spec.md section 4).
TRANSFER_KINDS = ("experience", "advice_query", "advice_reply")
#: The wire type tag of each transfer message -> its kind.
TRANSFER_KIND_OF = {"exp": "experience", "query": "advice_query", "reply": "advice_reply"}

# Exit codes of kth and of the node processes.
EXIT_OK = 0
EXIT_FAILED = 1  # kth run: a process failed; kth replay: a partial record
EXIT_CONFIG = 2  # bad input, reported in one line before any work starts
EXIT_NODE_FAILED = 3  # an agent node that cannot go on; the env server aborting the run
EXIT_STOPPED = 4  # an agent node stopped by the env server
EXIT_REJECTED = 5  # an agent node whose ready or report the env server rejected (a fatal error answer)
EXIT_INTERRUPTED = 130  # Ctrl-C or SIGTERM
