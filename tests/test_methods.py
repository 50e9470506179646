"""The registered methods as phases of one learner, and KT-Hybrid's switch at episode E (docs/spec.md section 3)."""

from __future__ import annotations

import pytest

from agent_node.methods import METHOD_NAMES, REGISTRY, Method, Phase, default_switch_episode, make_method, register


def test_the_paper_s_six_methods_and_super():
    assert set(METHOD_NAMES) == {"idqn", "metl-es", "etl", "kt-hybrid", "adhoc-td", "adhoc-visit", "super"}


@pytest.mark.parametrize(
    "name, share, advice, learning, mutate",
    [
        ("idqn", False, None, "replay", False),
        ("metl-es", True, None, "replay", False),
        ("etl", False, "kt", "replay", True),
        ("adhoc-td", False, "adhoc-td", "replay", False),
        ("adhoc-visit", False, "adhoc-visit", "replay", False),
    ],
)
def test_methods_without_switch_have_one_phase(name, share, advice, learning, mutate):
    m = make_method(name, 1000)
    assert m.switch_episode is None
    want = Phase(share=share, advice=advice, learning=learning, mutate=mutate)
    for e in (0, 99, 100, 999):
        assert m.phase(e) == want
    assert m.uses_advice == (advice is not None)


def test_kt_hybrid_igniting_before_E_boosting_from_E():
    m = make_method("kt-hybrid", 1000, switch_episode=300)
    igniting = Phase(share=True, advice=None, learning="replay", mutate=False)
    boosting = Phase(share=False, advice="kt", learning="online", mutate=False)
    assert m.phase(0) == igniting
    assert m.phase(299) == igniting
    assert m.phase(300) == boosting  # from E on
    assert m.phase(999) == boosting
    assert m.uses_advice


def test_kt_hybrid_default_E_is_ten_percent():
    # paper: 10,000 of 100,000
    assert default_switch_episode(100_000) == 10_000
    assert make_method("kt-hybrid", 100_000).switch_episode == 10_000
    assert make_method("kt-hybrid", 20_000).switch_episode == 2_000
    m = make_method("kt-hybrid", 50)  # 5
    assert m.phase(4).share and not m.phase(5).share


def test_kt_hybrid_E_at_zero_and_at_the_end():
    assert make_method("kt-hybrid", 100, 0).phase(0).learning == "online"
    # E = N: the whole run is Igniting (not beyond the run)
    m = make_method("kt-hybrid", 100, 100)
    assert all(m.phase(e).learning == "replay" for e in range(100))


def test_kt_hybrid_E_beyond_the_run_is_an_error():
    with pytest.raises(ValueError, match="beyond"):
        make_method("kt-hybrid", 100, 101)


def test_bad_methods_and_switches_rejected():
    with pytest.raises(ValueError, match="unknown method"):
        make_method("dqn", 100)
    with pytest.raises(ValueError, match="unknown method"):
        Method("kt_hybrid", 5)
    with pytest.raises(ValueError, match="needs a switch"):
        Method("kt-hybrid")
    with pytest.raises(ValueError):
        Method("kt-hybrid", -1)
    with pytest.raises(ValueError):
        make_method("kt-hybrid", 100, -1)
    for name in ("idqn", "metl-es", "etl", "adhoc-td", "adhoc-visit"):
        with pytest.raises(ValueError, match="no phase switch"):
            Method(name, 10)


@pytest.mark.parametrize("name", ["idqn", "metl-es", "etl", "adhoc-td", "adhoc-visit"])
def test_make_method_rejects_a_switch_for_methods_without_one(name):
    # regression: make_method() used to drop the switch silently (`kth run --method idqn --switch-episode 5`)
    with pytest.raises(ValueError, match="no phase switch"):
        make_method(name, 100, 10)


# ------------------------------------------------------------------ every registered method, picked up by itself
@pytest.mark.parametrize("name", METHOD_NAMES)
def test_every_registered_method_sends_only_the_kinds_the_registry_says(name):
    """A short sweep of each registered method: the kinds it never sends are 0, a kind it sends is counted."""
    import numpy as np

    from agent_node.accounting import TRANSFER_KINDS
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    episodes = 12
    method = make_method(name, episodes, episodes // 2 if REGISTRY[name].schedule.switch else None)
    engine = SweepEngine(scenario_config("3a5m"), method, episodes, np.arange(2))
    sent = sum(r.messages.sum(0) for r in engine.run_block(0, episodes))
    sends = REGISTRY[name].sends()
    for kind, count in zip(TRANSFER_KINDS, sent.tolist()):
        if kind not in sends:
            assert count == 0, (kind, count)
        elif kind != "advice_reply":  # a reply needs a qualified advisor, which a short run may not have
            assert count > 0, (kind, count)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_every_option_of_a_rule_is_refused_without_a_method_that_has_it(name):
    """An option owned by a rule or schedule of ``name`` passes with ``name`` and is refused with a method that
    has none of its owners (I-DQN has no rule)."""
    from agent_node.config import TransferConfig
    from agent_node.methods import check_transfer_options

    assert REGISTRY["idqn"].owners()[1:] == ()
    for owner in REGISTRY[name].owners():
        for option in owner.options:
            value = {"boost_learning": "window"} if option == "boost_window" else {}
            given = value | {option: getattr(TransferConfig(), option)}
            check_transfer_options([name], given)
            with pytest.raises(ValueError, match=f"applies to {owner.applies_to}"):
                check_transfer_options(["idqn"], given)


def test_the_registry_names_each_method_once_and_every_rule_is_known():
    from agent_node.advising import ADVICE_RULES
    from agent_node.methods import PAPER_METHODS
    from agent_node.sharing import SHARING_RULES
    from launch.report.markdown import PAPER_TABLE_1
    from protocol.messages import ADVICE_KINDS

    assert set(ADVICE_RULES) == set(ADVICE_KINDS)  # the wire knows every advice rule's kind
    for spec in REGISTRY.values():
        assert all(p.share in (None, *SHARING_RULES) and p.advice in (None, *ADVICE_RULES) for p in spec.phases())
        assert spec.summary
    with pytest.raises(ValueError, match="registered already"):
        register(REGISTRY["idqn"])
    assert all(set(PAPER_METHODS) == set(t) for t in PAPER_TABLE_1.values()) and set(PAPER_METHODS) <= set(REGISTRY)


def test_every_transfer_option_belongs_to_a_registered_rule_or_schedule():
    """A TransferConfig field no rule or schedule names would escape the checks and the records."""
    from dataclasses import fields

    from agent_node.config import LearnerConfig, TransferConfig, readings
    from agent_node.methods import owners
    from env_server.mnt_core import MNTConfig

    named = {f for o in owners() for f in (*o.options, *o.readings, *o.parameters)}
    assert named == {f.name for f in fields(TransferConfig)}
    recorded = readings(MNTConfig(), LearnerConfig(), TransferConfig())
    assert {f for o in owners() for f in o.readings} <= set(recorded)
    assert recorded["boost_lr"] == LearnerConfig().lr and recorded["boost_window"] is None  # resolved
