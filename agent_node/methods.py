"""The transfer methods: each one named composition of rules, in one registry (docs/spec.md section 3).

A method is a :class:`Schedule` of :class:`Phase` s; a phase names the rules in force in an episode: a sharing
rule (:mod:`agent_node.sharing`), an advice rule (:mod:`agent_node.advising`) and how the learner learns (from
replay, online from its latest transition, or from a window). Everything else that depends on the method (the
command lines' choices, the options a method takes, the message kinds it sends, ``kth report``'s rows,
``kth scale``'s predicted slopes, the tests) reads :data:`REGISTRY`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from agent_node import switching
from agent_node.advising import ADVICE_RULES, AdviceRule
from agent_node.config import LearnerConfig, TransferConfig
from agent_node.rule_options import OptionOwner
from agent_node.sharing import SHARING_RULES, SharingRule
from protocol.constants import TRANSFER_KINDS
from protocol.options import flag, option

#: The sharing rule ``Phase(share=True)`` stands for: the paper's trigger (Eq. 11-13).
PAPER_SHARING = "q-trigger"


@dataclass(frozen=True)
class Phase:
    """The rules in force during one episode."""

    share: str | bool | None  # the sharing rule's name, or None; True: the paper's Eq. 11-13 trigger (3.1)
    advice: str | None  # the advice rule's kind: None, "kt" (Eq. 14-15, 3.2), "adhoc-td" or "adhoc-visit" (3.4)
    learning: str  # "replay" (buffer of own and received experiences), "online" (Eq. 21) or "window"
    mutate: bool = False  # eTL's stochastic mutation of adopted advice
    lr: float | None = None  # the SGD rate of this phase; None: the learner's

    def __post_init__(self) -> None:
        share = PAPER_SHARING if self.share is True else None if self.share is False else self.share
        object.__setattr__(self, "share", share)
        if share is not None and share not in SHARING_RULES:
            raise ValueError(f"unknown sharing rule {share!r}; known: {', '.join(SHARING_RULES)}")
        if self.advice is not None and self.advice not in ADVICE_RULES:
            raise ValueError(f"unknown advice rule {self.advice!r}; known: {', '.join(ADVICE_RULES)}")

    @property
    def sharing_rule(self) -> SharingRule | None:
        return None if self.share is None else SHARING_RULES[self.share]

    @property
    def advice_rule(self) -> AdviceRule | None:
        return None if self.advice is None else ADVICE_RULES[self.advice]

    #: Every row plays this phase (see :class:`RowPhases`): no row is left out of its advice or sharing rule.
    advice_rows = None
    share_rows = None

    def groups(self) -> list[tuple["Phase", np.ndarray | None]]:
        """(phase, rows) of the episode: this phase, on every row."""
        return [(self, None)]


@dataclass(frozen=True, eq=False)
class RowPhases:
    """The phases of one episode when rows differ (``--switch-episode auto``): row b plays ``after`` where
    ``boost[b]``, else ``before``. The two may not name different advice or sharing rules; ``advice`` and
    ``share`` are the one each names, ``advice_rows`` and ``share_rows`` the (B,) rows whose phase has it."""

    before: Phase
    after: Phase
    boost: np.ndarray

    def __post_init__(self) -> None:
        for attr in ("advice", "share"):
            if len({getattr(p, attr) for p in (self.before, self.after)} - {None}) > 1:
                raise ValueError(f"the phases of a switch name two {attr} rules")

    def _with(self, attr: str) -> Phase:
        return self.before if getattr(self.before, attr) is not None else self.after

    @property
    def advice(self) -> str | None:
        return self._with("advice").advice

    @property
    def share(self) -> str | None:
        return self._with("share").share

    @property
    def mutate(self) -> bool:
        return self._with("advice").mutate

    def _rows(self, attr: str) -> np.ndarray:
        return np.where(self.boost, getattr(self.after, attr) is not None, getattr(self.before, attr) is not None)

    @property
    def advice_rows(self) -> np.ndarray:
        return self._rows("advice")

    @property
    def share_rows(self) -> np.ndarray:
        return self._rows("share")

    def groups(self) -> list[tuple[Phase, np.ndarray]]:
        """(phase, rows) of the episode: each phase with the (B,) rows that play it."""
        return [(self.before, ~self.boost), (self.after, self.boost)]


# ---------------------------------------------------------------------------------------------- schedules
class Schedule(OptionOwner):
    """Which phase is in force in which episode (its TransferConfig fields: :class:`OptionOwner`)."""

    switch = False  # the schedule changes phase at a switch episode E (given, or 10 % of the run)

    def phases(self, cfg: TransferConfig) -> tuple[Phase, ...]:
        """Every phase of a run with ``cfg``'s readings, in order."""
        raise NotImplementedError


@dataclass(frozen=True)
class OnePhase(Schedule):
    """The same phase in every episode."""

    phase: Phase

    def phases(self, cfg: TransferConfig) -> tuple[Phase, ...]:
        return (self.phase,)


@dataclass(frozen=True)
class Switch(Schedule):
    """``before`` until the switch episode E, then the phase that ``after`` makes of the run's readings."""

    before: Phase
    after: Callable[[TransferConfig], Phase]
    options: tuple[str, ...] = ()
    applies_to: str = ""
    readings_of: Callable[[LearnerConfig, TransferConfig], dict] = lambda learner, transfer: {}
    switch = True

    def phases(self, cfg: TransferConfig) -> tuple[Phase, ...]:
        return self.before, self.after(cfg)

    @property
    def readings(self) -> tuple[str, ...]:
        return tuple(self.readings_of(LearnerConfig(), TransferConfig()))

    def reading_values(self, learner: LearnerConfig, transfer: TransferConfig) -> dict:
        return self.readings_of(learner, transfer)


def boost_phase(cfg: TransferConfig) -> Phase:
    """KT-Hybrid's Boosting phase as the readings in ``cfg`` make it (default: advice, online learning, Eq. 21)."""
    return Phase(share=False, advice="kt" if cfg.boost_advice == "on" else None, learning=cfg.boost_learning,
                 lr=cfg.boost_lr)


def boost_readings(learner: LearnerConfig, transfer: TransferConfig) -> dict:
    """The Boosting phase's readings, resolved: the window only with window learning, the rate the learner's by
    default."""
    return {"boost_learning": transfer.boost_learning,
            "boost_window": transfer.boost_window if transfer.boost_learning == "window" else None,
            "boost_lr": learner.lr if transfer.boost_lr is None else transfer.boost_lr,
            "boost_advice": transfer.boost_advice}


#: The TransferConfig fields :func:`boost_phase` reads.
BOOST_OPTIONS = tuple(boost_readings(LearnerConfig(), TransferConfig()))


# ---------------------------------------------------------------------------------------------- the registry
@dataclass(frozen=True)
class MethodSpec:
    """A registered method: its name (on the command lines and in every record) and its schedule."""

    name: str
    schedule: Schedule
    summary: str  # one line, with the section of docs/spec.md that defines it

    def phases(self, cfg: TransferConfig | None = None) -> tuple[Phase, ...]:
        """Every phase a run of this method plays with ``cfg``'s readings (default: the defaults)."""
        return self.schedule.phases(cfg or TransferConfig())

    def sharing_rules(self, cfg: TransferConfig | None = None) -> tuple[SharingRule, ...]:
        """The sharing rules of its phases, each once."""
        return tuple(dict.fromkeys(p.sharing_rule for p in self.phases(cfg) if p.sharing_rule is not None))

    def advice_rules(self, cfg: TransferConfig | None = None) -> tuple[AdviceRule, ...]:
        """The advice rules of its phases, each once."""
        return tuple(dict.fromkeys(p.advice_rule for p in self.phases(cfg) if p.advice_rule is not None))

    def owners(self) -> tuple:
        """Its schedule and the rules of its phases: the owners of the options it takes."""
        return (self.schedule, *self.sharing_rules(), *self.advice_rules())

    def growth(self, phase: Phase | None = None) -> dict[str, tuple[float, str]]:
        """The transfer kinds it sends (in ``phase``, or in any phase by default readings), in the order of
        :data:`agent_node.accounting.TRANSFER_KINDS`, each with its rule's power of n and its source
        (:attr:`agent_node.rule_options.OptionOwner.grows`)."""
        phases = self.phases() if phase is None else (phase,)
        rules = [r for p in phases for r in (p.sharing_rule, p.advice_rule) if r is not None]
        grows = {kind: g for r in rules for kind, g in r.grows.items()}
        return {kind: grows[kind] for kind in TRANSFER_KINDS if kind in grows}

    def sends(self, phase: Phase | None = None) -> tuple[str, ...]:
        """The transfer message kinds it sends (in ``phase``, or in any phase by default readings), in the order of
        :data:`agent_node.accounting.TRANSFER_KINDS`."""
        return tuple(self.growth(phase))


REGISTRY: dict[str, MethodSpec] = {}


def register(spec: MethodSpec) -> MethodSpec:
    """Add ``spec`` to :data:`REGISTRY` (its name not taken)."""
    if spec.name in REGISTRY:
        raise ValueError(f"method {spec.name!r} is registered already")
    REGISTRY[spec.name] = spec
    return spec


_REPLAY = "replay"
register(MethodSpec("idqn", OnePhase(Phase(share=None, advice=None, learning=_REPLAY)),
                    "independent DQN learners, no transfer (section 2)"))
register(MethodSpec("metl-es", OnePhase(Phase(share=True, advice=None, learning=_REPLAY)),
                    "experience sharing by the Eq. 11-13 trigger (3.1)"))
register(MethodSpec("etl", OnePhase(Phase(share=None, advice="kt", learning=_REPLAY, mutate=True)),
                    "action advising by Eq. 14-15, adopted advice mutated (3.2)"))
register(MethodSpec("kt-hybrid", Switch(Phase(share=True, advice=None, learning=_REPLAY), boost_phase,
                                        BOOST_OPTIONS + switching.AUTO_OPTIONS, "the Boosting phase and its switch",
                                        boost_readings),
                    "MeTL-ES's sharing before the switch episode E, advice and online learning from E on (3.3)"))
register(MethodSpec("adhoc-td", OnePhase(Phase(share=None, advice="adhoc-td", learning=_REPLAY)),
                    "AdHocTD action advising (3.4)"))
register(MethodSpec("adhoc-visit", OnePhase(Phase(share=None, advice="adhoc-visit", learning=_REPLAY)),
                    "AdHocVisit action advising (3.4)"))
register(MethodSpec("super", OnePhase(Phase(share="super", advice=None, learning=_REPLAY)),
                    "SUPER: sharing the transitions of highest |TD error| (3.5)"))

METHOD_NAMES = tuple(REGISTRY)
#: The methods of the paper's Table 1, in its order: ``kth sweep``'s default methods.
PAPER_METHODS = ("idqn", "metl-es", "etl", "kt-hybrid")


def spec_of(name: str) -> MethodSpec:
    """The registered method ``name``; ValueError naming the known ones."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHOD_NAMES)}") from None


#: ``--switch-episode auto``: each agent chooses its own switch (agent_node/switching.py).
AUTO = "auto"


@dataclass(frozen=True)
class Method:
    """A named method of a run; ``switch_episode`` is a switching schedule's E (KT-Hybrid: Igniting before it,
    Boosting from it on), or ``"auto"``: each agent switches when ``rule`` says so; ``boost`` the phase from E on
    (the run's readings)."""

    name: str
    switch_episode: int | str | None = None
    boost: Phase = field(default=boost_phase(TransferConfig()), compare=False)
    rule: switching.SwitchRule | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        has_switch = spec_of(self.name).schedule.switch
        if has_switch and self.switch_episode is None:
            raise ValueError(f"method {self.name!r} needs a switch episode")
        if not has_switch and self.switch_episode is not None:
            raise ValueError(f"method {self.name!r} has no phase switch; do not give a switch episode")
        if self.auto:
            if self.rule is None:
                raise ValueError("--switch-episode auto needs a switch rule")
        elif self.switch_episode is not None and (isinstance(self.switch_episode, str) or self.switch_episode < 0):
            raise ValueError(f"switch episode must be >= 0 or 'auto', got {self.switch_episode!r}")

    @property
    def spec(self) -> MethodSpec:
        return REGISTRY[self.name]

    @property
    def auto(self) -> bool:
        """Each agent chooses its own switch (``--switch-episode auto``)."""
        return self.switch_episode == AUTO

    def phase(self, episode: int) -> Phase:
        """The rules in force in ``episode`` (0-based); with ``auto``, see :meth:`episode_phase`."""
        if self.auto:
            raise ValueError("with --switch-episode auto the phase of an episode is each agent's own")
        first = self.spec.phases()[0]
        if self.spec.schedule.switch and episode >= self.switch_episode:
            return self.boost
        return first

    def episode_phase(self, rule_state: dict[str, np.ndarray], episode: int) -> Phase | RowPhases:
        """The rules in force in ``episode`` for the rows of a learner whose ``rule_state`` it is: one phase
        where every row plays it, else the :class:`RowPhases` of the rows' own switches."""
        if not self.auto:
            return self.phase(episode)
        boost = switching.boosting(rule_state, episode)
        first = self.spec.phases()[0]
        if boost.all() or not boost.any():
            return self.boost if boost.all() else first
        return RowPhases(first, self.boost, boost)

    def boosting(self, rule_state: dict[str, np.ndarray], episode: int, batch: int) -> np.ndarray:
        """(B,) bool: the rows of a learner (its ``rule_state``, ``batch`` rows) that play ``episode`` in the
        phase after the switch."""
        if self.auto:
            return switching.boosting(rule_state, episode)
        return np.full(batch, self.spec.schedule.switch and episode >= self.switch_episode)

    @property
    def announced_switch(self) -> int | None:
        """The switch episode a ``ready`` announces: E, or nil for ``auto`` (every agent its own) and for a method
        without a switch."""
        return None if self.auto else self.switch_episode

    def sharing_rule_at(self, episode: int) -> SharingRule | None:
        """The sharing rule of an agent's phase in ``episode`` (with ``auto``: the one of its phases that has one),
        what the env server lets an action announce."""
        if self.auto:
            return next((p.sharing_rule for p in self.phases if p.sharing_rule is not None), None)
        return self.phase(episode).sharing_rule

    def advice_kind(self, episode: int) -> str | None:
        """The advice rule a query of ``episode`` may name (an advisor answers it in any phase of its own)."""
        if self.auto:
            return next((p.advice for p in self.phases if p.advice is not None), None)
        return self.phase(episode).advice

    @property
    def phases(self) -> tuple[Phase, ...]:
        """Every phase of the run, in order."""
        first = self.spec.phases()[0]
        return (first, self.boost) if self.spec.schedule.switch else (first,)

    @property
    def sharing_rules(self) -> tuple[SharingRule, ...]:
        """The sharing rules of the run's phases, each once (their state lives in the learner)."""
        return tuple(dict.fromkeys(p.sharing_rule for p in self.phases if p.sharing_rule is not None))

    @property
    def uses_advice(self) -> bool:
        """True when some episode of this method asks for advice."""
        return any(p.advice is not None for p in self.phases)


def parse_switch_episode(text: str) -> int | str:
    """``--switch-episode``: an episode number or ``auto`` (argparse type)."""
    import argparse

    if text == AUTO:
        return AUTO
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an episode number or 'auto', got {text!r}") from None


def switch_episode_option():
    """KT-Hybrid's E as an option (kth sweep, kth run and the agent node)."""
    return option(None, "KT-Hybrid's E, the first episode of the Boosting phase; 'auto': each agent switches by "
                  "--switch-rule (docs/spec.md section 3.6)", parse=parse_switch_episode, metavar="{E,auto}",
                  default_text="10% of --episodes")


def default_switch_episode(n_episodes: int) -> int:
    """KT-Hybrid's E where the user gives none: 10 % of the episodes (paper: 10,000 of 100,000)."""
    return n_episodes // 10


def make_method(name: str, n_episodes: int, switch_episode: int | str | None = None,
                transfer: TransferConfig | None = None) -> Method:
    """The method ``name`` for a run of ``n_episodes``, with E defaulted for methods that switch, and the
    phase after the switch of ``transfer``'s readings (and, with ``auto``, its switch rule)."""
    spec = spec_of(name)
    if not spec.schedule.switch:
        return Method(name, switch_episode)  # rejects a switch episode for a method without a switch
    transfer = transfer or TransferConfig()
    if switch_episode == AUTO:
        return Method(name, AUTO, spec.phases(transfer)[-1], switching.SWITCH_RULES[transfer.switch_rule])
    e = default_switch_episode(n_episodes) if switch_episode is None else switch_episode
    if isinstance(e, int) and e > n_episodes:
        raise ValueError(f"switch episode {e} is beyond the {n_episodes} episodes of the run")
    return Method(name, e, spec.phases(transfer)[-1])


def check_auto_options(switch_episode: int | str | None, transfer: dict) -> None:
    """ValueError for an option of the automatic switch (a key of the ``transfer`` overrides) without
    ``--switch-episode auto``."""
    for name in switching.AUTO_OPTIONS:
        if name in transfer and switch_episode != AUTO:
            raise ValueError(f"{flag(name)} applies to --switch-episode auto")


def switching_methods(methods: Iterable[str]) -> list[str]:
    """The ``methods`` whose schedule has a switch episode (those that take --switch-episode)."""
    return [m for m in methods if spec_of(m).schedule.switch]


def unused_transfer_options(methods: Iterable[str], transfer: dict) -> dict[str, str]:
    """The options of ``transfer`` (TransferConfig overrides) that apply only to a rule or schedule that no method
    of ``methods`` has: name -> why."""
    methods = list(methods)
    unused = {}
    for owner in dict.fromkeys(o for spec in REGISTRY.values() for o in spec.owners()):
        users = [name for name, spec in REGISTRY.items() if owner in spec.owners()]
        for name in owner.options:
            if name in transfer and not any(m in users for m in methods):
                unused[name] = (f"{flag(name)} applies to {owner.applies_to} ({', '.join(users)}), and no method "
                                f"of the run ({', '.join(methods)}) has it")
    return unused


def check_transfer_options(methods: Iterable[str], transfer: dict) -> None:
    """ValueError for an option given (a key of the ``transfer`` overrides) that no method of the run uses."""
    for why in unused_transfer_options(methods, transfer).values():
        raise ValueError(why)
    if "boost_window" in transfer and transfer.get("boost_learning") != "window":
        raise ValueError("--boost-window applies to --boost-learning window")


def owners() -> list[OptionOwner]:
    """Every registered method's schedule, then every sharing rule, then every advice rule, each once."""
    specs = list(REGISTRY.values())
    found = [s.schedule for s in specs] + [r for s in specs for r in s.sharing_rules()]
    return list(dict.fromkeys(found + [r for s in specs for r in s.advice_rules()]))


def transfer_readings(learner: LearnerConfig, transfer: TransferConfig) -> dict:
    """The readings of the registered rules and schedules, resolved (the transfer part of
    :func:`agent_node.config.readings`)."""
    out: dict = {}
    for owner in owners():
        out |= owner.reading_values(learner, transfer)
    return out
