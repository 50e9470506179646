"""The options of the shared learner and of the transfer rules, torch-free (``kth --help`` stays fast).

Each field is one option (:func:`protocol.options.option`): its flag, type, default, bounds and help.
The readings the paper leaves open are listed with their evidence in docs/spec.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.options import check, option

SCALE_FORMS = ("text", "printed")


@dataclass(frozen=True)
class LearnerConfig:
    """The shared I-DQN learner (docs/spec.md, "The learner")."""

    hidden: int = option(36, "units in each of the two hidden layers", min=1)
    lr: float = option(0.5, "SGD learning rate", above=0, finite=True)
    gamma: float = option(0.5, "discount of the bootstrapped target", min=0, below=1)
    buffer_size: int = option(10_000, "replay capacity per agent, in transitions", min=1)
    batch_size: int = option(32, "replay minibatch size", min=1)
    target_sync: int = option(100, "learning steps between copies of the online network to the target", min=1)
    eps_start: float = option(0.5, "exploration rate at the first episode (annealed linearly)", min=0, max=1)
    eps_end: float = option(0.005, "exploration rate at the last episode", min=0, max=1)

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True)
class TransferConfig:
    """Parameters of the transfer rules (docs/spec.md, "Transfer methods")."""

    share_a: float = option(5.0, "a of Eq. 13's sharing scale", finite=True)
    share_b: float = option(0.001, "b of Eq. 13's sharing scale", finite=True)
    scale_form: str = option("text", "Eq. 13: 'text' Q*(1+exp(a-b*tau)), 'printed' Q/(1+exp(a-b*tau))",
                             choices=SCALE_FORMS)
    etl_mutation: float = option(0.1, "eTL: probability that an adopted advice becomes a random feasible action",
                                 min=0, max=1)
    adhoc_v_ask: float = option(0.5, "AdHoc: v_a of P_ask = (1 + v_a) ** -sqrt(n(s))", min=0, finite=True)
    adhoc_v_give_visit: float = option(0.4, "AdHocVisit: v_b of P_give", min=0, finite=True)
    adhoc_v_give_td: float = option(1.5, "AdHocTD: v_b of P_give", min=0, finite=True)
    adhoc_ask_budget: int = option(1000, "AdHoc: advice an agent may take in a run", min=0)
    adhoc_give_budget: int = option(1000, "AdHoc: advice an agent may give in a run", min=0)

    def __post_init__(self) -> None:
        check(self)
