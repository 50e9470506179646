"""The six transfer methods as phases of one learner (SPEC section 3).

A method says, for each episode, whether experiences are broadcast, which advice rule
is on, and whether the learner learns from replay or online from its latest transition.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.options import option


@dataclass(frozen=True)
class Phase:
    """The rules in force during one episode."""

    share: bool  # broadcast experiences by Eq. 11-13 (3.1)
    advice: str | None  # None, "kt" (Eq. 14-15, 3.2), "adhoc-td" or "adhoc-visit" (3.4)
    learning: str  # "replay" (buffer of own and received experiences) or "online" (Eq. 21)
    mutate: bool = False  # eTL's stochastic mutation of adopted advice


_IDQN = Phase(share=False, advice=None, learning="replay")
_SHARE = Phase(share=True, advice=None, learning="replay")
_BOOST = Phase(share=False, advice="kt", learning="online")

#: name -> (phase before the switch episode, phase from it on or None if there is no switch)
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
            return after
        return before

    @property
    def uses_advice(self) -> bool:
        """True when some episode of this method asks for advice."""
        return any(p is not None and p.advice is not None for p in _PHASES[self.name])


def switch_episode_option():
    """KT-Hybrid's E as an option (kth sweep, kth run and the agent node)."""
    return option(None, "KT-Hybrid's E, the first episode of the Boosting phase", min=0,
                  default_text="10% of --episodes")


def default_switch_episode(n_episodes: int) -> int:
    """KT-Hybrid's E where the user gives none: 10 % of the episodes (paper: 10,000 of 100,000)."""
    return n_episodes // 10


def make_method(name: str, n_episodes: int, switch_episode: int | None = None) -> Method:
    """The method ``name`` for a run of ``n_episodes``, with E defaulted for methods that switch."""
    if name not in _PHASES:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHOD_NAMES)}")
    if _PHASES[name][1] is None:
        return Method(name, switch_episode)  # rejects a switch episode for a method without a switch
    e = default_switch_episode(n_episodes) if switch_episode is None else switch_episode
    if e > n_episodes:
        raise ValueError(f"switch episode {e} is beyond the {n_episodes} episodes of the run")
    return Method(name, e)
