"""The compiled learner step (agent_node._kernel) against the torch path, bit for bit.

Skipped where the extension is not built (the torch path is then the only one, and the rest of
the suite tests it). The kernel's bits are the same on every CPU; torch's depend on the CPU's MKL
orders. Where they are the kernel's (:func:`_torch_orders_match`, a probe of two episodes), the
paths are compared bit for bit over every episode; elsewhere (seen on an AMD EPYC) to float32
rounding, episode by episode from the same state (the torch engine is given the kernel's state after
each): the same math, not the same bits.
"""

from __future__ import annotations

import os
import subprocess
import sys
import types
from fractions import Fraction

import numpy as np
import pytest

from agent_node import kernel
from agent_node.kernel import builds
from agent_node.methods import REGISTRY, make_method
from agent_node.qnet import init_qnet

_kernel = pytest.importorskip("agent_node._kernel", reason="the compiled kernel is not built here")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_compiled_kt_answers_equal_the_pairwise_numpy_answers_on_every_build():
    """The KT answers of every other agent of a seed to every asking agent (eTL, KT-Hybrid's Boosting) in one
    kernel call, against the learner's pairwise numpy ``answer``, bit for bit on every build: on a learned state
    with ties of l, h and M drawn on purpose, zero and negative M, all-infeasible masks and no asking rows."""
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    rng = np.random.default_rng(3)
    try:
        for isa in builds():
            _kernel.use_isa(isa)
            engine = SweepEngine(scenario_config("3a5m"), make_method("etl", 4), 4, [0, 1, 2, 3])
            for episode in range(2):
                engine.run_episode(episode)
            lr, b = engine.learner, len(engine.learner.tau)
            assert lr.compiled_step is not None
            given = 0
            for trial in range(20):
                obs = rng.random((b, lr.buffer.obs_dim), dtype=np.float32)
                mask = rng.random((b, 5)) < 0.6
                mask[trial % b] = False
                asking = rng.random(b) < (0.0 if trial == 0 else 0.7)
                lr.successes = rng.integers(0, 3, b)
                lr.max_q = rng.choice([0.0, -0.5, 0.3, 0.6, 2.0], b)
                significance = rng.choice([0.0, 0.5, 0.9, 1.0], b)
                compiled = lr.kt_answer_all(obs, mask, asking, significance, 3)
                pairwise = engine._answers_by_pair("kt", obs, mask, asking, significance, 2, trial)
                for field in ("gives", "action", "successes", "significance"):
                    got, want = getattr(compiled, field), getattr(pairwise, field)
                    assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), f"{isa} {trial} {field}"
                given += int(compiled.gives.sum())
                assert trial > 0 or not asking.any() and not compiled.gives.any()
            assert given > 0  # the answers that qualify were compared too, not only the ones that do not
    finally:
        _kernel.use_isa(_kernel.BEST_ISA)


def test_compiled_kt_adoption_equals_the_numpy_adoption_on_every_build():
    """The KT rule's adoption (Eq. 15's rank, the advised or own action, eTL's mutation) in one kernel call, against
    the numpy ``adopt`` of a learner on the numpy step (``"c-update"``), bit for bit on every build: answers whose
    ``l * h`` tie on purpose, rows with no answer, all-infeasible masks, with and without the mutation."""
    from agent_node.decisions import Answers, Decision
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    rng = np.random.default_rng(7)
    b, n = 12, 3
    try:
        for isa in builds():
            _kernel.use_isa(isa)
            learners = {}
            for path in ("c", "c-update"):
                with kernel.use(path):
                    engine = SweepEngine(scenario_config("3a5m"), make_method("etl", 4), 4, [0, 1, 2, 3])
                learners[path] = engine.learner
            assert learners["c"].compiled_step is not None and learners["c-update"].compiled_step is None
            adopted = mutated = 0
            for trial in range(40):
                gives = rng.random((b, n)) < (0.0 if trial == 0 else 0.5)
                answers = Answers(gives, rng.integers(0, 5, (b, n)), rng.integers(0, 3, (b, n)),
                                  rng.choice([0.0, 0.25, 0.5, 1.0], (b, n)))
                decision = Decision(np.zeros((b, 5), np.float32), rng.integers(0, 5, b), np.zeros(b), np.zeros(b))
                mask = rng.random((b, 5)) < 0.6
                mask[trial % b] = False
                for mutate in (False, True):
                    got, want = (learners[p].adopt("kt", decision, None, mask, answers, mutate, trial % 4, trial % 30)
                                 for p in ("c", "c-update"))
                    assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), f"{isa} {trial} {mutate}"
                    mutated += mutate * int((got != learners["c"].adopt("kt", decision, None, mask, answers, False,
                                                                        trial % 4, trial % 30)).sum())
                adopted += int(gives.any(1).sum())
            assert adopted > 0 and mutated > 0  # advice was adopted and mutated, not only left alone
    finally:
        _kernel.use_isa(_kernel.BEST_ISA)


def test_compiled_keyed_draws_equal_protocol_keyed_random():
    """A learner's episode table of keyed draws in one kernel call, against protocol.keyed_random.uniforms, bit
    for bit: keys of large and negative seeds and agents (the field's -1), large episodes, every purpose."""
    from protocol.keyed_random import Purpose, uniforms

    rng = np.random.default_rng(9)
    for trial in range(30):
        b, steps, count = (int(x) for x in rng.integers(1, 40, 3))
        seeds = rng.integers(-2**62, 2**62, b) if trial % 2 else rng.integers(0, 100, b)
        agents = rng.integers(-1, 20, b)
        episode, purpose = int(rng.integers(0, 2**40)), int(rng.choice(list(Purpose)))
        got = np.empty((steps, b, count))
        _kernel.uniforms(seeds, agents, episode, purpose, got)
        want = uniforms(seeds[None, :], agents[None, :], episode, np.arange(steps)[:, None], purpose, count)
        assert got.tobytes() == want.tobytes(), trial


def test_compiled_peer_stores_equal_the_numpy_stores():
    """The engine's own-then-received stores and Eq. 12 slots in one kernel call (``store_peers``), against the
    numpy :class:`~agent_node.learner.Peers` incoming through :meth:`ReplayBuffer.add`, bit for bit, buffers
    wrapping around."""
    from agent_node.learner import Peers
    from agent_node.replay import ReplayBuffer, Transitions

    rng = np.random.default_rng(13)
    n, s, dim, cap = 3, 4, 18, 5
    b = n * s
    agents = np.tile(np.arange(n), s)
    compiled, numpy_ = ReplayBuffer(b, cap, dim, _kernel), ReplayBuffer(b, cap, dim)
    slots = {k: np.zeros((b, n)) for k in ("c", "numpy")}
    for step in range(12):
        own = Transitions(rng.random((b, dim), dtype=np.float32), rng.integers(0, 5, b),
                          rng.random(b, dtype=np.float32), rng.random((b, dim), dtype=np.float32),
                          rng.random((b, 5)) < 0.6, rng.random(b) < 0.2)
        acted, shared, q = rng.random(b) < 0.8, rng.random(b) < 0.5, rng.random(b)
        peers = Peers(shared & acted, own, q, n)
        _kernel.store_peers(compiled.data, cap, compiled.size, compiled.ptr, acted, peers.shared, n, own.obs,
                            own.next_obs, own.action, own.reward, own.next_mask, own.terminal, q, slots["c"])
        numpy_.add(acted, own)
        for inc in peers.incoming(agents):
            numpy_.add(inc.valid, inc.transitions)
            rows = np.flatnonzero(inc.valid)
            slots["numpy"][rows, inc.sender[rows]] = inc.q[rows]
        for name in ("data", "size", "ptr"):
            assert getattr(compiled, name).tobytes() == getattr(numpy_, name).tobytes(), f"{step} {name}"
        assert slots["c"].tobytes() == slots["numpy"].tobytes(), step
    assert numpy_.size.min() == cap  # every buffer wrapped around


def _states_equal(a: dict, b: dict, bitwise: bool = True) -> list[str]:
    """Keys whose arrays differ in any bit (or, not ``bitwise``, beyond float32 rounding)."""
    if bitwise:
        return [k for k in a if a[k].tobytes() != b[k].tobytes()]
    return [k for k in a if not np.allclose(np.asarray(a[k], np.float64), np.asarray(b[k], np.float64),
                                            rtol=1e-4, atol=1e-6)]


def _engines(name: str, scenario: str, n_episodes: int, seeds: list[int], switch: int | None = None,
             transfer: dict | None = None) -> dict:
    """path -> a sweep engine of the method on that path."""
    from agent_node.config import TransferConfig
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    transfer_cfg = TransferConfig(**(transfer or {}))
    method = make_method(name, n_episodes, switch, transfer_cfg)
    engines = {}
    for path in ("torch", "c"):
        with kernel.use(path):
            engines[path] = SweepEngine(scenario_config(scenario), method, n_episodes, seeds,
                                        transfer_cfg=transfer_cfg)
        assert (engines[path].learner._kernel is not None) == (path == "c")
    return engines


def _torch_orders_match() -> bool:
    """Whether torch's bits are the kernel's on this CPU: idqn, two episodes (learning from the first)."""
    engines = _engines("idqn", "3a5m", 2, [0])
    for episode in range(2):
        for e in engines.values():
            e.run_episode(episode)
    return not _states_equal(engines["torch"].state_dict(), engines["c"].state_dict())


_PROBE: list[bool] = []


def _bitwise() -> bool:
    """:func:`_torch_orders_match`, probed once, at the first comparison (not at collection)."""
    if not _PROBE:
        _PROBE.append(_torch_orders_match())
    return _PROBE[0]


def _run_both(name: str, scenario: str, n_episodes: int, seeds: list[int], switch: int | None = None,
              transfer: dict | None = None) -> None:
    engines = _engines(name, scenario, n_episodes, seeds, switch, transfer)
    bitwise = _bitwise()
    for episode in range(n_episodes):
        rt, rc = (engines[p].run_episode(episode) for p in ("torch", "c"))
        assert rt.outcomes.tolist() == rc.outcomes.tolist(), f"episode {episode}"
        assert rt.messages.tolist() == rc.messages.tolist(), f"episode {episode}"
        differ = _states_equal(engines["torch"].state_dict(), engines["c"].state_dict(), bitwise)
        assert not differ, f"episode {episode}: {differ} differ"
        if not bitwise:
            engines["torch"].load_state_dict(engines["c"].state_dict())
    tau = engines["c"].learner.tau
    assert tau.min() > 0  # every learner did learn
    if switch is not None:
        assert engines["c"].method.phase(n_episodes - 1).learning == (transfer or {}).get("boost_learning", "online")


@pytest.mark.parametrize("name", ["idqn", "metl-es", "etl", "adhoc-td"])
def test_replay_methods_equal_state_by_state(name):
    _run_both(name, "3a5m", 8, [0, 1])


def test_kt_hybrid_equal_across_its_switch():
    # Igniting (replay, sharing) for episodes 0-3, Boosting (online, KT advice) from 4 on
    _run_both("kt-hybrid", "3a5m", 8, [0, 1], switch=4)


@pytest.mark.parametrize("boost", [{"boost_learning": "window", "boost_window": 40, "boost_lr": 0.1},
                                   {"boost_learning": "online", "boost_lr": 0.05}])
def test_kt_hybrid_boosting_readings_equal(boost):
    """The Boosting window (a minibatch of its own store) and the Boosting rate reach the kernel as they reach torch."""
    _run_both("kt-hybrid", "3a5m", 8, [0, 1], switch=3, transfer=boost)


@pytest.mark.slow
@pytest.mark.parametrize("name,scenario,episodes,switch", [("idqn", "3a5m", 30, None), ("kt-hybrid", "3a5m", 30, 15),
                                                            ("kt-hybrid", "15a3m", 8, 4)])
def test_many_episodes_equal_state_by_state(name, scenario, episodes, switch):
    _run_both(name, scenario, episodes, [0, 1, 2], switch)


_STEP_CASES = [(name, None) for name in REGISTRY] + [
    ("kt-hybrid", {"boost_learning": "replay"}), ("kt-hybrid", {"boost_learning": "window", "boost_window": 40})]


@pytest.mark.parametrize("name,transfer", _STEP_CASES,
                         ids=[n + ("" if t is None else "-" + t["boost_learning"]) for n, t in _STEP_CASES])
def test_compiled_step_equals_the_numpy_step_on_every_build(name, transfer):
    """The compiled step (act, store, learn) against the numpy step around the same update (``"c-update"``), bit
    for bit after every episode, for every registered method (KT-Hybrid across its switch, each Boosting learning),
    on every build this CPU runs; and every build ends in the same state."""
    from agent_node.config import TransferConfig
    from env_server.mnt_core import scenario_config
    from launch.sweep.engine import SweepEngine

    cfg = TransferConfig(**(transfer or {}))
    n_episodes = 5
    method = make_method(name, n_episodes, 2 if name == "kt-hybrid" else None, cfg)
    finals = {}
    try:
        for isa in builds():
            _kernel.use_isa(isa)
            engines = {}
            for path in ("c", "c-update"):
                with kernel.use(path):
                    engines[path] = SweepEngine(scenario_config("3a5m"), method, n_episodes, [0, 1], transfer_cfg=cfg)
            assert engines["c"].learner.compiled_step is not None and engines["c-update"].learner.compiled_step is None
            for episode in range(n_episodes):
                rc, ru = (engines[p].run_episode(episode) for p in ("c", "c-update"))
                assert rc.outcomes.tolist() == ru.outcomes.tolist(), f"{isa} episode {episode}"
                assert rc.messages.tolist() == ru.messages.tolist(), f"{isa} episode {episode}"
                differ = _states_equal(engines["c"].state_dict(), engines["c-update"].state_dict())
                assert not differ, f"{isa} episode {episode}: {differ} differ"
            assert engines["c"].learner.tau.min() > 0
            finals[isa] = b"".join(a.tobytes() for a in engines["c"].state_dict().values())
    finally:
        _kernel.use_isa(_kernel.BEST_ISA)
    assert len(set(finals.values())) == 1, f"builds differ: {list(finals)}"


def test_act_explores_and_exploits_as_epsilon_greedy():
    """``act`` against policy.epsilon_greedy on rows that explore, exploit, have no feasible action or are done."""
    from agent_node.policy import epsilon_greedy

    b, dim = 8, 28
    rng = np.random.default_rng(3)
    net = init_qnet(np.arange(b), np.zeros(b, np.int64), dim, 36)
    obs = (rng.random((b, dim)) < 0.3).astype(np.float32)
    mask = rng.random((b, 5)) < 0.6
    mask[0] = False  # nothing feasible: action 0
    active = np.ones(b, bool)
    active[1] = False
    u = rng.random((b, 2))
    max_q = np.array([0.0, 0.9, 0.1, 0.7, 0.0, 0.3, 0.95, 0.5])
    q = np.empty((b, 5), np.float32)
    action, new_max, sig = np.empty(b, np.int64), np.empty(b), np.empty(b)
    for eps in (0.0, 0.5, 1.0):
        _kernel.act(net.arrays(), obs, mask, active, u, eps, max_q, q, action, new_max, sig)
        want_q = np.empty_like(q)
        _kernel.forward(net.arrays(), np.arange(b), obs, want_q)
        want = epsilon_greedy(want_q, mask, eps, u)
        q_own = want_q[np.arange(b), want].astype(np.float64)
        want_max = np.where(active, np.maximum(max_q, q_own), max_q)
        assert q.tobytes() == want_q.tobytes() and action.tolist() == want.tolist()
        assert new_max.tobytes() == want_max.tobytes()
        assert sig.tobytes() == np.divide(q_own, want_max, out=np.zeros(b), where=want_max > 0).tobytes()
    assert action[0] == 0


def _random_problem(obs_dim: int = 28, b: int = 6, k: int = 32):
    rng = np.random.default_rng(11)
    online = init_qnet(np.arange(b), np.zeros(b, np.int64), obs_dim, 36)
    target = init_qnet(np.arange(b) + 100, np.zeros(b, np.int64), obs_dim, 36)
    data = (rng.random((200, 2 * obs_dim + 8)) < 0.4).astype(np.float32)
    data[:, 2 * obs_dim] = rng.integers(0, 5, 200)
    data[:, 2 * obs_dim + 1] = rng.choice([-1.0, 0.0, 1.0], 200)
    index = rng.integers(0, 200, (b, k))
    return online, target, data, index


@pytest.mark.parametrize("obs_dim", [18, 28])
def test_every_build_gives_the_same_bits(obs_dim):
    """The AVX-512, AVX2 and baseline builds (those this CPU can run) agree on updates and forwards."""
    results = {}
    try:
        for isa in builds():
            _kernel.use_isa(isa)
            online, target, data, index = _random_problem(obs_dim)
            rows = np.array([0, 2, 3, 5])
            lr, sync = np.full(4, 0.5, np.float32), np.array([False, True, False, False])
            for _ in range(5):
                _kernel.update(online.arrays(), target.arrays(), data, index[rows], rows, lr, 0.5, sync)
                _kernel.update(online.arrays(), target.arrays(), data, np.ascontiguousarray(index[rows, :1]), rows,
                               lr, 0.5, sync)
            q = np.empty((6, 5), np.float32)
            _kernel.forward(online.arrays(), np.arange(6), data[:6, :obs_dim].copy(), q)
            results[isa] = b"".join(a.tobytes() for a in online.arrays() + target.arrays()) + q.tobytes()
    finally:
        _kernel.use_isa(_kernel.BEST_ISA)
    assert len(set(results.values())) == 1, f"builds differ: {list(results)}"


def _spread() -> np.ndarray:
    """Inputs across exp's range and past it, the special values, and the same shuffled (so that one register
    holds lanes of both the common case and the edges)."""
    x = np.concatenate([np.linspace(-120, 100, 200_001, dtype=np.float32),
                        np.array([0.0, -0.0, np.inf, -np.inf, 88.72283935546875, -103.97208404541015625, -87.0, 88.0,
                                  np.nextafter(np.float32(-87.0), np.float32(0)), np.nextafter(np.float32(88.0),
                                                                                            np.float32(0))],
                                 dtype=np.float32)])
    return np.concatenate([x, np.random.default_rng(0).permutation(x)])


def _on_build(isa: str, fn, *xs: np.ndarray) -> np.ndarray:
    """``fn(*xs, out)`` of the kernel run by the build ``isa``; the best build in use again after."""
    out = np.empty_like(xs[0])
    try:
        _kernel.use_isa(isa)
        fn(*xs, out)
    finally:
        _kernel.use_isa(_kernel.BEST_ISA)
    return out


@pytest.mark.parametrize("isa", builds())
def test_exp_equals_numpy_over_a_spread_of_inputs(isa):
    x = np.concatenate([_spread(), np.array([np.nan], np.float32)])
    out = _on_build(isa, _kernel.expf, x)
    with np.errstate(all="ignore"):
        assert out.tobytes() == np.exp(x).tobytes()


@pytest.mark.parametrize("isa", builds())
def test_sigmoid_equals_numpy_over_a_spread_of_inputs(isa):
    """The kernel's sigmoid is qnet.py's numpy one, 1 / (1 + exp(-z)) in float32 (NaN inputs aside)."""
    z = _spread()
    out = _on_build(isa, _kernel.sigmoid, z)
    with np.errstate(all="ignore"):
        want = np.float32(1.0) / (np.float32(1.0) + np.exp(-z))
    assert out.tobytes() == want.tobytes()


@pytest.mark.slow
@pytest.mark.parametrize("isa", [_kernel.BEST_ISA])
def test_exp_and_sigmoid_equal_numpy_over_every_float32(isa):
    """Every one of the 2**32 float32 inputs, in blocks, on the build in use (~2.5 CPU-minutes a build: run it
    with another build's name to check that one); NaN inputs give a NaN (the kernel's exp returns the input NaN
    itself, payload and all, where numpy may quiet a signalling one)."""
    out = np.empty(1 << 24, np.float32)
    for start in range(0, 1 << 32, 1 << 24):
        x = np.arange(start, start + (1 << 24), dtype=np.uint64).astype(np.uint32).view(np.float32)
        keep = ~np.isnan(x)
        with np.errstate(all="ignore"):
            out = _on_build(isa, _kernel.expf, x)
            assert out[keep].tobytes() == np.exp(x[keep]).tobytes(), f"exp, block from {start:#x}"
            assert np.isnan(out[~keep]).all()
            out = _on_build(isa, _kernel.sigmoid, x)
            want = np.float32(1.0) / (np.float32(1.0) + np.exp(-x[keep]))
        assert out[keep].tobytes() == want.tobytes(), f"sigmoid, block from {start:#x}"
        assert np.isnan(out[~keep]).all()


def _fma_exact(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a * b + c rounded once to float32 (nearest, ties to even), from the exact rational sum: the oracle."""
    top = Fraction(2**128 - 2**103)  # halfway from the largest float32 to 2**128: from there on, inf
    out = np.empty(len(a), np.float32)
    for i, (x, y, z) in enumerate(zip(a.tolist(), b.tolist(), c.tolist())):
        exact = Fraction(x) * Fraction(y) + Fraction(z)
        if abs(exact) >= top:
            out[i] = np.inf if exact > 0 else -np.inf
            continue
        near = np.float32(float(exact))  # within one float32 step of the answer (rounded twice at worst)
        cands = [f for f in (np.nextafter(near, np.float32(-np.inf)), near, np.nextafter(near, np.float32(np.inf)))
                 if np.isfinite(f)]
        out[i] = min(cands, key=lambda f: (abs(Fraction(float(f)) - exact), int(f.view(np.uint32)) & 1))
    return out


def _double_then_float(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a * b + c in double, then rounded to float32: two roundings (what an exact FMA must not do)."""
    with np.errstate(over="ignore"):
        return (a.astype(np.float64) * b + c).astype(np.float32)


def _hard_fma_inputs(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triples whose exact sum lies just below a midpoint between two float32s: a product 2**(2s - 24)
    (1 - m**2 2**-2j), j >= 15, beside a c whose last place is 2**(2s - 23). Where m**2 2**-2j < 2**-29 the sum
    is closer to the midpoint than half a double's last place: rounded first to double it lands on the midpoint,
    and then to float32 on the wrong side."""
    j = rng.integers(15, 24, n)
    m = rng.choice([1, 3, 5, 7], n) * (j <= 21) + (j > 21)
    scale = np.exp2(rng.integers(-20, 20, n).astype(np.float64))
    a = (scale * np.exp2(-12.0) * (1 + m * np.exp2(-j.astype(np.float64)))).astype(np.float32)
    b = (scale * np.exp2(-12.0) * (1 - m * np.exp2(-j.astype(np.float64)))).astype(np.float32)
    c = (scale**2 * (1 + rng.integers(0, 1 << 23, n) * np.exp2(-23.0))).astype(np.float32)
    sign = rng.choice(np.array([-1.0, 1.0], np.float32), n)
    return a * sign, b, c * sign


@pytest.mark.parametrize("isa", builds())
def test_fused_multiply_add_rounds_once_on_every_build(isa):
    """The kernel's sums are fused multiply-adds, one rounding each; where the CPU has no FMA instruction the
    baseline build computes them in double with a sum rounded to odd (kth_fma_exact, _kernel_math.h). Hand cases
    where rounding the double sum to float32 gives the wrong neighbour, then constructed and random triples
    against the exact rational answer."""
    f = np.float32
    two = 2.0
    a = np.array([two**-12 * (1 + two**-18), two**-12 * (1 + two**-12), -(two**-12 * (1 + two**-18)), np.inf,
                  np.nan, 1.0, -0.0, np.finfo(np.float32).max, two**-75], f)
    b = np.array([two**-12 * (1 - two**-18), two**-12 * (1 - two**-12 + two**-24), two**-12 * (1 - two**-18), 1.0,
                  1.0, 1.0, 1.0, 1.5, two**-75 * (1 + two**-23)], f)
    c = np.array([1 + two**-23, 1.0, -(1 + two**-23), 1.0, 1.0, -1.0, -0.0, 0.0, 0.0], f)
    # exact sums 1 + 2**-23 + 2**-24 - 2**-60 (just below a midpoint: down to 1 + 2**-23, where the double
    # sum's tie goes to 1 + 2**-22), 1 + 2**-24 + 2**-60 (just above: up to 1 + 2**-23, the double tie's 1),
    # the first negated, inf, NaN, an exact +0, -0 + -0, overflow, a subnormal just above half the smallest
    want = np.array([1 + two**-23, 1 + two**-23, -(1 + two**-23), np.inf, np.nan, 0.0, -0.0, np.inf, two**-149], f)
    assert _on_build(isa, _kernel.fma, a, b, c).tobytes() == want.tobytes()
    assert _double_then_float(a, b, c)[:2].tolist() == [1 + two**-22, 1.0]  # the double sum's ties
    rng = np.random.default_rng(0)
    ha, hb, hc = _hard_fma_inputs(3000, rng)
    bits = rng.integers(0, 1 << 32, (3, 3000), dtype=np.uint64).astype(np.uint32)
    ra, rb = bits[0].view(f), bits[1].view(f)
    with np.errstate(all="ignore"):
        rc = ((ra * rb).view(np.uint32) ^ (bits[2] & np.uint32(0x807FFFFF))).view(f)  # c of the product's exponent
        finite = np.isfinite(ra) & np.isfinite(rb) & np.isfinite(rc)
    a, b, c = (np.concatenate([h, r[finite]]) for h, r in ((ha, ra), (hb, rb), (hc, rc)))
    out = _on_build(isa, _kernel.fma, a, b, c)
    assert out.tobytes() == _fma_exact(a, b, c).tobytes()
    assert (_double_then_float(a, b, c)[:3000] != out[:3000]).sum() > 100  # the constructed triples are hard ones


def test_the_built_kernel_is_this_trees_and_a_stale_build_is_refused_by_name():
    """A build of other entry points (a tree updated without a rebuild) is named with the fix, not run."""
    assert _kernel.ABI == kernel.ABI and kernel.stale(_kernel) is None
    for built in (types.SimpleNamespace(ABI=kernel.ABI - 1), types.SimpleNamespace()):
        why = kernel.stale(built)
        assert "stale build" in why and f"needs {kernel.ABI}" in why and "pip install -e ." in why


def test_bad_input_is_an_error_not_memory_corruption():
    online, target, data, index = _random_problem()
    rows, lr, sync = np.array([0, 1]), np.full(2, 0.5, np.float32), np.zeros(2, bool)
    args = (online.arrays(), target.arrays())
    bad_action = data.copy()
    bad_action[index[1, 3], 2 * 28] = 7.0
    before = online.w1.copy()
    with pytest.raises(ValueError, match="action outside"):
        _kernel.update(*args, bad_action, index[:2], rows, lr, 0.5, sync)
    assert np.array_equal(online.w1[1], before[1])  # the row with the bad sample was not changed
    with pytest.raises(IndexError, match="transition index"):
        _kernel.update(*args, data, index[:2] + 1000, rows, lr, 0.5, sync)
    with pytest.raises(IndexError, match="network index"):
        _kernel.update(*args, data, index[:2], np.array([0, 6]), lr, 0.5, sync)
    with pytest.raises(TypeError, match="int64"):
        _kernel.update(*args, data, index[:2].astype(np.int32), rows, lr, 0.5, sync)
    with pytest.raises(ValueError, match="shape"):
        _kernel.update(*args, data, index[:2, :5].copy(), rows, lr, 0.5, sync)
    with pytest.raises(ValueError, match="rows of"):
        _kernel.update(*args, data[:, :-1].copy(), index[:2], rows, lr, 0.5, sync)


def test_bad_step_input_is_an_error_not_memory_corruption():
    """``store`` and ``learn`` check positions, sizes, draws and shapes before writing."""
    b, dim, cap = 2, 28, 40
    online = init_qnet(np.arange(b), np.zeros(b, np.int64), dim, 36)
    target = online.clone()
    data = np.zeros((b * cap, 2 * dim + 8), np.float32)
    size, ptr = np.array([cap, cap]), np.array([0, 3])
    rows, obs = np.ones(b, bool), np.zeros((b, dim), np.float32)
    tr = (obs, obs, np.array([1, 7]), np.zeros(b, np.float32), np.zeros((b, 5), bool), np.zeros(b, bool))
    _kernel.store(data, cap, size, ptr, rows, *tr)
    assert ptr.tolist() == [1, 4] and data[0, 2 * dim] == 1.0 and data[cap + 3, 2 * dim] == 7.0
    with pytest.raises(IndexError, match="position"):
        _kernel.store(data, cap, size, np.array([0, cap]), rows, *tr)
    with pytest.raises(ValueError, match="store"):
        _kernel.store(data[:-1], cap, size, ptr, rows, *tr)
    tau, lr, before = np.zeros(b, np.int64), np.full(b, 0.5, np.float32), online.w1.copy()
    args = (online.arrays(), target.arrays(), data, cap)
    with pytest.raises(ValueError, match="action outside"):  # row 1 draws the action 7 stored above
        _kernel.learn(*args, size, np.array([False, True]), np.full((b, 32), 3.5 / cap), tau, lr, 0.5, 100)
    with pytest.raises(ValueError, match="u outside"):
        _kernel.learn(*args, size, rows, np.full((b, 32), 1.0), tau, lr, 0.5, 100)
    with pytest.raises(IndexError, match="buffer size"):
        _kernel.learn(*args, np.array([cap + 1, 0]), rows, np.zeros((b, 32)), tau, lr, 0.5, 100)
    with pytest.raises(ValueError, match="draws"):
        _kernel.learn(*args, size, rows, np.zeros((b, 16)), tau, lr, 0.5, 100)
    assert np.array_equal(online.w1, before) and tau.tolist() == [0, 0]  # nothing was changed
    assert _kernel.learn(*args, np.array([cap, 31]), rows, np.zeros((b, 32)), tau, lr, 0.5, 1) == 1
    assert tau.tolist() == [1, 0] and np.array_equal(online.w1[0], target.w1[0])  # row 0 learnt and synced


def test_unsupported_shapes_take_the_torch_path():
    with kernel.use("c"):
        assert kernel.for_shape(36, 32, 28) is not None
        assert kernel.for_shape(32, 32, 28) is None  # hidden 32: orders not probed
        assert kernel.for_shape(36, 16, 28) is None
        assert kernel.for_shape(36, 32, 8) is None  # one-row layers under 400 multiply-adds
    with kernel.use("torch"):
        assert kernel.for_shape(36, 32, 28) is None


def _path_in_subprocess(value: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, KTH_KERNEL=value)
    code = "from agent_node import kernel; from protocol.versions import versions; print(versions()['learner_kernel'])"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def test_env_var_forces_the_path_and_versions_record_it():
    torch_run, c_run, bad = (_path_in_subprocess(v) for v in ("torch", "c", "fast"))
    assert torch_run.returncode == 0 and torch_run.stdout.strip() == "torch (KTH_KERNEL=torch)"
    assert c_run.returncode == 0 and c_run.stdout.startswith(f"c-{_kernel.BEST_ISA} ")
    assert bad.returncode == 2 and bad.stderr.strip() == (
        "kth: KTH_KERNEL must be one of auto, c, torch, c-avx512, c-avx2, c-generic, got 'fast'")


def test_env_var_names_a_build_that_runs_the_same_bits_or_says_which_this_cpu_runs():
    """KTH_KERNEL=c-generic makes the baseline build the chosen one, and every result's versions name it (that
    each build gives the same bits: the tests above); a build the CPU lacks is refused with the builds it has."""
    code = ("from agent_node import kernel; from protocol.versions import versions; "
            "print(versions()['learner_kernel']); print(kernel.CHOSEN_BUILD)")
    generic = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, KTH_KERNEL="c-generic"),
                             capture_output=True, text=True, timeout=120)
    assert generic.returncode == 0, generic.stderr
    path, chosen = generic.stdout.split("\n")[:2]
    assert path.startswith("c-generic (hidden 36") and path.endswith("(KTH_KERNEL=c-generic)") and chosen == "generic"
    missing = [b for b in kernel.BUILDS if b not in builds()]
    if missing:
        r = _path_in_subprocess(f"c-{missing[0]}")
        assert r.returncode == 2 and r.stderr.strip() == (
            f"kth: KTH_KERNEL=c-{missing[0]}: this CPU runs the builds {', '.join(builds())}")


def test_checkpoint_with_nan_weights_is_refused():
    from agent_node.config import LearnerConfig, TransferConfig
    from agent_node.learner import BatchedLearner

    lr = BatchedLearner(LearnerConfig(), TransferConfig(), 28, np.array([0]), np.array([0]), 3)
    state = {k: v.copy() for k, v in lr.state_dict().items()}
    state["online.2"][0, 3, 4] = float("nan")
    with pytest.raises(ValueError, match="non-finite values in online.2"):
        lr.load_state_dict(state)


_NODE_WITHOUT_TORCH = """
import sys
import numpy as np
from agent_node.methods import Phase
from agent_node.node import AgentNode, AgentNodeConfig
from agent_node.replay import Transitions

def node(resume):
    return AgentNode(AgentNodeConfig(agent=1, method="metl-es", episodes=6, run_id="t", checkpoint_dir=sys.argv[1],
                                     checkpoint_every=2, resume_episode=resume))

a = node(0)
rng = np.random.default_rng(0)
for step in range(40):  # 40 transitions: from the 32nd on, a replay update per step
    obs = (rng.random((1, 28)) < 0.3).astype(np.float32)
    a.learner.decide(obs, np.ones((1, 5), bool), np.ones(1, bool), 0, step % 30, 0.5)
    own = Transitions(obs, rng.integers(0, 5, 1), rng.random(1, dtype=np.float32), obs[:, ::-1].copy(),
                      np.ones((1, 5), bool), np.zeros(1, bool))
    a.learner.end_step(Phase(share=True, advice=None, learning="replay"), own, np.ones(1, bool), [], np.zeros(1, bool),
                       obs, 0, step % 30)
a._save_checkpoint(2)
b = node(2)
sa, sb = a.learner.state_dict(), b.learner.state_dict()
same = sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k]) for k in sa)
print(a.learner.path, int(a.learner.tau[0]), same, "torch" in sys.modules)
"""


def test_a_node_on_the_kernel_path_never_imports_torch(tmp_path):
    """Learning, a checkpoint (.npz) and a resume from it in a fresh process: torch is never imported."""
    env = dict(os.environ, KTH_KERNEL="c")
    r = subprocess.run([sys.executable, "-c", _NODE_WITHOUT_TORCH, str(tmp_path)], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["c", "9", "True", "False"]  # 9 updates: steps 31 .. 39
    assert (tmp_path / "ep00000002" / "agent_1.npz").is_file()
    with np.load(tmp_path / "ep00000002" / "agent_1.npz", allow_pickle=False) as z:
        assert z["learner.tau"].tolist() == [9] and str(z["method"]) == "metl-es"



def test_a_build_this_cpu_cannot_run_is_refused_with_the_ones_it_can():
    """``kernel.build`` (the bench's ``--builds``): a build this CPU cannot run is a ValueError that lists the ones
    it can, the fastest first."""
    with pytest.raises(ValueError, match="'sse9' cannot run here \\(this CPU runs: " + ", ".join(builds())):
        with kernel.build("sse9"):
            pass
