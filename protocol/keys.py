"""The key layout of a run: every key of run ``<run_id>`` lies under ``kth/<run_id>/``.

Two runs never hear each other as long as their run ids differ, even on one router.
Agents are named ``agent_<i>`` (0-based, as in the PettingZoo env); the env server is
``env``. See ``protocol/README.md`` for who publishes and who subscribes on each key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "kth"
ENV_NODE = "env"
_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")
_AGENT = re.compile(r"^agent_(0|[1-9][0-9]{0,5})$")


def agent_name(agent: int) -> str:
    """``agent_<i>``."""
    if isinstance(agent, bool) or not isinstance(agent, int) or agent < 0:
        raise ValueError(f"agent id must be an integer >= 0, got {agent!r}")
    return f"agent_{agent}"


def parse_agent(name: str) -> int | None:
    """The id in ``agent_<i>``; None for anything else (``agent_01``, ``env``, ``agent_x``)."""
    m = _AGENT.match(name)
    return int(m.group(1)) if m else None


def check_run_id(run_id: str) -> str:
    """``run_id`` if it is one key chunk of letters, digits, ``_ . -`` (no ``/``, wildcards or ``$``)."""
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        raise ValueError(
            f"run id {run_id!r} is not valid: use 1-128 letters, digits, '_', '.', '-', starting with a letter or digit"
        )
    return run_id


@dataclass(frozen=True)
class Keys:
    """Every key expression of one run."""

    run_id: str

    def __post_init__(self) -> None:
        check_run_id(self.run_id)

    @property
    def root(self) -> str:
        return f"{ROOT}/{self.run_id}"

    # -- environment traffic (env server <-> agents); counted apart from transfer traffic
    def obs(self, agent: int | str = "*") -> str:
        """Env server -> agent: the observation message of each step."""
        return f"{self.root}/env/obs/{_who(agent)}"

    def act(self, agent: int | str = "*") -> str:
        """Agent -> env server: the agent's action of a step."""
        return f"{self.root}/env/act/{_who(agent)}"

    def eval_obs(self, agent: int | str = "*") -> str:
        """Env server -> agent: the observation of each step of a greedy evaluation episode."""
        return f"{self.root}/env/eval_obs/{_who(agent)}"

    def eval_act(self, agent: int | str = "*") -> str:
        """Agent -> env server: the agent's greedy action in an evaluation step."""
        return f"{self.root}/env/eval_act/{_who(agent)}"

    @property
    def state(self) -> str:
        """Env server -> viewers: the field after every step."""
        return f"{self.root}/env/state"

    # -- transfer traffic (agent <-> agents); what the paper counts
    def exp(self, agent: int | str = "*") -> str:
        """Agent -> other agents: an experience broadcast (publisher's id in the key)."""
        return f"{self.root}/exp/{_who(agent)}"

    def skip(self, agent: int | str = "*") -> str:
        """Agent -> other agents: no experience of a step from it (a rule that decides after the transition)."""
        return f"{self.root}/skip/{_who(agent)}"

    def advice(self, agent: int | str = "*") -> str:
        """An agent's advice queryable; advisees ``get`` on ``advice/*``, advisors reply on their own key."""
        return f"{self.root}/advice/{_who(agent)}"

    # -- control traffic
    def ready(self, agent: int | str = "*") -> str:
        """Agent -> env server: subscriptions are declared; repeated until the run starts."""
        return f"{self.root}/ctl/ready/{_who(agent)}"

    def alive(self, node: int | str = "*") -> str:
        """Liveliness token of each node (``agent_<i>`` or ``env``): its disappearance means it died."""
        return f"{self.root}/ctl/alive/{_who(node)}"

    def report(self, agent: int | str = "*") -> str:
        """Agent -> env server: the agent's counters at the end of the run."""
        return f"{self.root}/ctl/report/{_who(agent)}"

    def error(self, agent: int | str = "*") -> str:
        """Env server -> agent: a ``ready`` or ``report`` on that agent's key was rejected, and why."""
        return f"{self.root}/ctl/error/{_who(agent)}"

    @property
    def progress(self) -> str:
        """Env server -> launcher/viewers: one message per finished episode."""
        return f"{self.root}/ctl/progress"

    @property
    def stop(self) -> str:
        """Env server -> everyone: the run is over (or aborted, with the reason)."""
        return f"{self.root}/ctl/stop"

    @property
    def everything(self) -> str:
        """Every key of the run (for a recorder)."""
        return f"{self.root}/**"

    def last_chunk(self, key: str) -> str:
        """The final chunk of ``key`` (the node name of per-node keys)."""
        return str(key).rsplit("/", 1)[-1]


def _who(node: int | str) -> str:
    if isinstance(node, str):
        if node != "*" and node != ENV_NODE and parse_agent(node) is None:
            raise ValueError(f"node must be 'agent_<i>', 'env' or '*', got {node!r}")
        return node
    return agent_name(node)
