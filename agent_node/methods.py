"""The six transfer methods as phases of one learner (docs/spec.md section 3).

A method says, for each episode, whether experiences are broadcast, which advice rule
is on, and whether the learner learns from replay or online from its latest transition.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

from agent_node.config import TransferConfig
from protocol.options import flag, option


@dataclass(frozen=True)
class Phase:
    """The rules in force during one episode."""

    share: bool  # broadcast experiences by Eq. 11-13 (3.1)
    advice: str | None  # None, "kt" (Eq. 14-15, 3.2), "adhoc-td" or "adhoc-visit" (3.4)
    learning: str  # "replay" (buffer of own and received experiences), "online" (Eq. 21) or "window"
    mutate: bool = False  # eTL's stochastic mutation of adopted advice
    lr: float | None = None  # the SGD rate of this phase; None: the learner's
    window: int | None = None  # "window" learning: minibatches from the latest this many own transitions


_IDQN = Phase(share=False, advice=None, learning="replay")
_SHARE = Phase(share=True, advice=None, learning="replay")



def boost_phase(cfg: TransferConfig) -> Phase:
    """KT-Hybrid's Boosting phase as the readings in ``cfg`` make it (default: advice, online learning, Eq. 21)."""
    return Phase(share=False, advice="kt" if cfg.boost_advice == "on" else None, learning=cfg.boost_learning,
                 lr=cfg.boost_lr, window=cfg.boost_window if cfg.boost_learning == "window" else None)


_BOOST = boost_phase(TransferConfig())

#: name -> (phase before the switch episode, the default phase from it on or None if there is no switch)
_PHASES: dict[str, tuple[Phase, Phase | None]] = {
    "idqn": (_IDQN, None),
    "metl-es": (_SHARE, None),
    "etl": (Phase(share=False, advice="kt", learning="replay", mutate=True), None),
    "kt-hybrid": (_SHARE, _BOOST),
    "adhoc-td": (Phase(share=False, advice="adhoc-td", learning="replay"), None),
    "adhoc-visit": (Phase(share=False, advice="adhoc-visit", learning="replay"), None),
}

METHOD_NAMES = tuple(_PHASES)


@dataclass(frozen=True)
class Method:
    """A named method; ``switch_episode`` is KT-Hybrid's E (Igniting before it, Boosting from it on)."""

    name: str
    switch_episode: int | None = None
    boost: Phase = field(default=_BOOST, compare=False)  # the phase from the switch on (--boost-* readings)

    def __post_init__(self) -> None:
        if self.name not in _PHASES:
            raise ValueError(f"unknown method {self.name!r}; known: {', '.join(METHOD_NAMES)}")
        has_switch = _PHASES[self.name][1] is not None
        if has_switch and self.switch_episode is None:
            raise ValueError(f"method {self.name!r} needs a switch episode")
        if not has_switch and self.switch_episode is not None:
            raise ValueError(f"method {self.name!r} has no phase switch; do not give a switch episode")
        if self.switch_episode is not None and self.switch_episode < 0:
            raise ValueError(f"switch episode must be >= 0, got {self.switch_episode}")

    def phase(self, episode: int) -> Phase:
        """The rules in force in ``episode`` (0-based)."""
        before, after = _PHASES[self.name]
        if after is not None and episode >= self.switch_episode:
            return self.boost
        return before

    @property
    def uses_advice(self) -> bool:
        """True when some episode of this method asks for advice."""
        before, after = _PHASES[self.name]
        return before.advice is not None or (after is not None and self.boost.advice is not None)


def switch_episode_option():
    """KT-Hybrid's E as an option (kth sweep, kth run and the agent node)."""
    return option(None, "KT-Hybrid's E, the first episode of the Boosting phase", min=0,
                  default_text="10% of --episodes")


def default_switch_episode(n_episodes: int) -> int:
    """KT-Hybrid's E where the user gives none: 10 % of the episodes (paper: 10,000 of 100,000)."""
    return n_episodes // 10


def make_method(name: str, n_episodes: int, switch_episode: int | None = None,
                transfer: TransferConfig | None = None) -> Method:
    """The method ``name`` for a run of ``n_episodes``, with E defaulted for methods that switch, and the
    Boosting phase of ``transfer``'s readings."""
    if name not in _PHASES:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHOD_NAMES)}")
    if _PHASES[name][1] is None:
        return Method(name, switch_episode)  # rejects a switch episode for a method without a switch
    e = default_switch_episode(n_episodes) if switch_episode is None else switch_episode
    if e > n_episodes:
        raise ValueError(f"switch episode {e} is beyond the {n_episodes} episodes of the run")
    return Method(name, e, boost_phase(transfer or TransferConfig()))


#: Options of the Boosting phase (TransferConfig fields): an error for a run with no method that has one.
BOOST_OPTIONS = ("boost_learning", "boost_window", "boost_lr", "boost_advice")


def unused_transfer_options(methods: Iterable[str], transfer: dict) -> dict[str, str]:
    """The readings of ``transfer`` (TransferConfig overrides) that no method of ``methods`` uses: name -> why."""
    methods = list(methods)
    boosting = [m for m in methods if _PHASES[m][1] is not None]
    kt = [m for m in methods if any(p is not None and p.advice == "kt" for p in _PHASES[m])]
    unused = {}
    for name in transfer:
        if name in BOOST_OPTIONS and not boosting:
            unused[name] = (f"{flag(name)} applies to the Boosting phase, and no method of the run "
                            f"({', '.join(methods)}) has one (kt-hybrid does)")
        elif name == "ask_prob" and not kt:
            unused[name] = (f"--ask-prob applies to the KT advice rules (etl, kt-hybrid), and no method of the run "
                            f"({', '.join(methods)}) uses them")
    return unused


def check_transfer_options(methods: Iterable[str], transfer: dict) -> None:
    """ValueError for a reading given (a key of the ``transfer`` overrides) that no method of the run uses."""
    for why in unused_transfer_options(methods, transfer).values():
        raise ValueError(why)
    if "boost_window" in transfer and transfer.get("boost_learning") != "window":
        raise ValueError("--boost-window applies to --boost-learning window")
