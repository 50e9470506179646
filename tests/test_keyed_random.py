"""Counter-based keyed randomness (docs/spec.md section 4), checked against an independent pure-Python splitmix64."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.keyed_random import FIELD, Purpose, random_bits, uniforms

MASK64 = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15


def py_mix(z: int) -> int:
    """The splitmix64 finaliser on Python ints (arbitrary precision, reduced mod 2**64 by hand)."""
    z &= MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def py_bits(seed: int, agent: int, episode: int, step: int, purpose: int, count: int) -> list[int]:
    """The chain documented in protocol/keyed_random.py, written out with integer arithmetic.

    h = mix(seed + G); h = mix(h ^ (field + G)) for field in (agent, episode, step, purpose);
    output i (1-based) = mix(h + i * G), everything mod 2**64 (negative fields two's complement).
    """
    h = py_mix((seed & MASK64) + GOLDEN)
    for f in (agent, episode, step, purpose):
        h = py_mix(h ^ (((f & MASK64) + GOLDEN) & MASK64))
    return [py_mix((h + i * GOLDEN) & MASK64) for i in range(1, count + 1)]


def py_uniform(bits: int) -> float:
    # top 53 bits / 2**53
    return (bits >> 11) / 9007199254740992.0


def test_pure_python_finaliser_matches_published_splitmix64():
    # Standard splitmix64 seeded with 0: state += G, output mix(state). Its first two outputs are the
    # published reference values 0xE220A8397B1DCDAF and 0x6E789E6AA1B965F4, which anchors py_mix
    # (and therefore this test file) to splitmix64 independently of the code under test.
    assert py_mix(GOLDEN) == 0xE220A8397B1DCDAF
    assert py_mix((2 * GOLDEN) & MASK64) == 0x6E789E6AA1B965F4


def test_known_output_for_one_key():
    # key (seed 0, agent 0, episode 0, step 0, purpose LAYOUT = 1), first two outputs
    expected = py_bits(0, 0, 0, 0, 1, 2)
    # the same two numbers written out, so that a change of py_bits would also show
    assert expected == [13901967284270231801, 7111231323493966558]
    got = random_bits(0, 0, 0, 0, Purpose.LAYOUT, 2)
    assert got.dtype == np.uint64
    assert [int(v) for v in got] == expected


@pytest.mark.parametrize(
    "key",
    [
        (7, 2, 12345, 29, int(Purpose.EXPLORE)),
        (29, FIELD, 99_999, 0, int(Purpose.LAYOUT)),  # agent -1 = 2**64 - 1 after the cast
        (2**40 + 3, 14, 0, 17, int(Purpose.GIVE)),
    ],
)
def test_bits_and_uniforms_match_pure_python(key):
    seed, agent, episode, step, purpose = key
    expected = py_bits(seed, agent, episode, step, purpose, 4)
    assert [int(v) for v in random_bits(seed, agent, episode, step, purpose, 4)] == expected
    u = uniforms(seed, agent, episode, step, purpose, 4)
    assert u.dtype == np.float64
    assert list(u) == [py_uniform(b) for b in expected]


def test_same_key_same_numbers_and_counter_prefix():
    a = uniforms(3, 1, 10, 5, Purpose.REPLAY, 32)
    b = uniforms(3, 1, 10, 5, Purpose.REPLAY, 32)
    assert np.array_equal(a, b)
    # the counter selects outputs of one state: asking for fewer numbers gives the prefix
    assert np.array_equal(uniforms(3, 1, 10, 5, Purpose.REPLAY, 5), a[:5])


@pytest.mark.parametrize("field", range(5))
def test_each_key_field_changes_the_numbers(field):
    base = [3, 1, 10, 5, int(Purpose.EXPLORE)]
    other = list(base)
    other[field] += 1
    a = uniforms(*base, 8)
    b = uniforms(*other, 8)
    assert not np.any(a == b)


def test_different_purposes_never_share_numbers():
    draws = [uniforms(0, 0, 0, 0, p, 4) for p in Purpose]
    flat = np.concatenate(draws)
    assert len(np.unique(flat)) == len(flat)


def test_vectorised_keys_equal_scalar_calls():
    seeds = np.array([0, 1, 2, 0])
    agents = np.array([0, 0, 2, FIELD])
    got = uniforms(seeds, agents, 4, 7, Purpose.ASK, 3)
    assert got.shape == (4, 3)
    for b in range(4):
        assert np.array_equal(got[b], uniforms(int(seeds[b]), int(agents[b]), 4, 7, Purpose.ASK, 3))
    # broadcasting: episode as a column against seeds as a row
    grid = uniforms(np.array([0, 1])[None, :], 0, np.array([0, 5])[:, None], 0, Purpose.LAYOUT, 2)
    assert grid.shape == (2, 2, 2)
    assert np.array_equal(grid[1, 0], uniforms(0, 0, 5, 0, Purpose.LAYOUT, 2))


def test_uniforms_in_unit_interval_and_roughly_uniform():
    u = uniforms(np.arange(1000), 0, 0, 0, Purpose.RANDOM_POLICY, 100).ravel()
    assert u.min() >= 0.0 and u.max() < 1.0
    # 100,000 draws: the mean has std 1/sqrt(12 * 1e5) = 0.00091; allow ~5.5 std
    assert abs(u.mean() - 0.5) < 0.005
    # each tenth of [0, 1) holds 10 % +- 0.5 % (std of a count fraction: sqrt(.09 / 1e5) = 0.00095)
    counts = np.histogram(u, bins=10, range=(0.0, 1.0))[0] / u.size
    assert np.all(np.abs(counts - 0.1) < 0.005)
