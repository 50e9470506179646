"""The options of the shared learner and of the transfer rules, torch-free (``kth --help`` stays fast).

Each field is one option (:func:`protocol.options.option`): its flag, type, default, bounds and help.
The readings the paper leaves open are listed with their evidence in docs/spec.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent_node.switching import SWITCH_RULES
from protocol.options import check, option

SCALE_FORMS = ("text", "printed")
BOOST_LEARNING = ("online", "replay", "window")
ON_OFF = ("on", "off")
TAU_UNITS = ("updates", "episodes")


@dataclass(frozen=True)
class LearnerConfig:
    """The shared I-DQN learner (docs/spec.md section 2)."""

    hidden: int = option(36, "units in each of the two hidden layers", min=1)
    lr: float = option(0.5, "SGD learning rate", above=0, finite=True)
    gamma: float = option(0.9, "discount of the bootstrapped target (the reference's 0.9 with the sparse reward; 0.5 with the immediate one)", min=0, below=1)
    buffer_size: int = option(10_000, "replay capacity per agent, in transitions", min=1)
    batch_size: int = option(32, "replay minibatch size", min=1)
    target_sync: int = option(100, "learning steps between copies of the online network to the target", min=1)
    eps_start: float = option(0.5, "exploration rate at the first episode (annealed linearly)", min=0, max=1)
    eps_end: float = option(0.005, "exploration rate at the last episode", min=0, max=1)

    def __post_init__(self) -> None:
        check(self)


@dataclass(frozen=True)
class TransferConfig:
    """Parameters of the transfer rules (docs/spec.md section 3)."""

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
    # The readings of docs/spec.md section 6; the defaults are the reading of the published results.
    boost_learning: str = option("online", "Boosting phase (Eq. 21): 'online' one step on the latest own transition, "
                                 "'replay' the Igniting phase's replay learning, 'window' minibatches from the latest "
                                 "--boost-window own transitions", choices=BOOST_LEARNING)
    boost_window: int = option(1000, "own transitions the Boosting window holds (it starts empty at E)", min=1)
    boost_lr: float | None = option(None, "SGD learning rate in the Boosting phase", above=0, finite=True,
                                    default_text="the learner's --lr")
    boost_advice: str = option("on", "'off': the Boosting phase asks nobody (it still learns as --boost-learning)",
                               choices=ON_OFF)
    tau_unit: str = option("updates", "what tau of Eq. 13 counts: the agent's learning 'updates' or 'episodes'",
                           choices=TAU_UNITS)
    ask_prob: float = option(1.0, "probability that an acting agent asks for advice in a step (KT rules: the "
                             "Boosting phase and eTL), a keyed draw", min=0, max=1)
    super_bandwidth: float = option(0.1, "SUPER: share a transition whose |TD error| is above the (1 - B) quantile of "
                                    "the window (0 shares nothing, 1 every transition)", min=0, max=1, finite=True)
    super_window: int = option(1500, "SUPER: own transitions whose |TD error| the quantile is taken over", min=1)
    # --switch-episode auto (agent_node/switching.py): each agent's own switch to the Boosting phase
    switch_rule: str = option("page-hinkley", "--switch-episode auto: 'page-hinkley' switches when the agent's success "
                              "per episode has clearly risen (Page-Hinkley), 'plateau' when its success rate stops "
                              "rising from one --switch-window to the next", choices=tuple(SWITCH_RULES))
    switch_delta: float = option(0.005, "--switch-episode auto, page-hinkley: the drift of the success per episode "
                                 "the test tolerates (delta)", min=0, finite=True)
    switch_lambda: float = option(5.0, "--switch-episode auto, page-hinkley: the threshold (lambda) of the "
                                  "cumulated rise", above=0, finite=True)
    switch_window: int = option(500, "--switch-episode auto, plateau: episodes per window", min=1)
    switch_gain: float = option(0.01, "--switch-episode auto, plateau: the smallest rise of the success rate from one "
                                "window to the next that is still learning", finite=True)

    def __post_init__(self) -> None:
        check(self)


def check_together(learner: LearnerConfig, transfer: TransferConfig) -> None:
    """ValueError for options that do not fit together across the two configs."""
    if transfer.boost_learning == "window" and transfer.boost_window < learner.batch_size:
        raise ValueError(f"--boost-window {transfer.boost_window} is smaller than a minibatch "
                         f"(--batch-size {learner.batch_size})")


def readings(mnt, learner: LearnerConfig, transfer: TransferConfig) -> dict:
    """Every reading of docs/spec.md that a run makes, resolved (defaults included), for config files and reports:
    those the registered rules and schedules declare (``agent_node.methods.transfer_readings``), the task's and
    the learner's."""
    from agent_node.methods import transfer_readings  # the registry's rules (they read this module's configs)

    return transfer_readings(learner, transfer) | {"collision": mnt.collision, "n_agents": mnt.n_agents,
                                                   "reward_mode": mnt.reward_mode, "gamma": learner.gamma}
