"""The six methods as phases of one learner, and KT-Hybrid's switch at episode E (docs/spec.md section 3)."""

from __future__ import annotations

import pytest

from agent_node.methods import METHOD_NAMES, Method, Phase, default_switch_episode, make_method


def test_the_six_methods():
    assert set(METHOD_NAMES) == {"idqn", "metl-es", "etl", "kt-hybrid", "adhoc-td", "adhoc-visit"}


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
