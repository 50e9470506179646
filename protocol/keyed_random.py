"""Counter-based randomness: every draw is a pure function of where it is made.

A draw is keyed by ``(seed, agent, episode, step, purpose)`` plus a counter for
several numbers at one key. The same key gives the same bits in every process,
whatever the scheduling, which is what lets the process runtime and the
in-process engine produce the same episodes (docs/spec.md section 4).

The generator is a splitmix64 chain: each key field is folded in with the
splitmix64 finaliser, and the counter selects an output of the final state.
All arithmetic is on ``uint64`` numpy arrays, so it vectorises over any shape
of keys and is bit-for-bit identical on every platform numpy supports.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))

#: ``agent`` value for draws that belong to the field, not to one agent.
FIELD = -1


class Purpose(IntEnum):
    """What a draw is for; part of the key so that uses never share numbers."""

    LAYOUT = 1
    INIT_WEIGHTS = 2
    EXPLORE = 3
    REPLAY = 4
    MUTATION = 5
    ASK = 6
    GIVE = 7
    RANDOM_POLICY = 8
    EVAL_LAYOUT = 9


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def _u64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.int64).astype(np.uint64)


def random_bits(seed, agent, episode, step, purpose: int, count: int) -> np.ndarray:
    """Return ``uint64`` bits of shape ``broadcast(seed, agent, episode, step) + (count,)``."""
    with np.errstate(over="ignore"):
        h = _mix(_u64(seed) + _GOLDEN)
        for field in (agent, episode, step, int(purpose)):
            h = _mix(h ^ (_u64(field) + _GOLDEN))
        counters = np.arange(1, count + 1, dtype=np.uint64) * _GOLDEN
        return _mix(h[..., None] + counters)


def uniforms(seed, agent, episode, step, purpose: int, count: int) -> np.ndarray:
    """Return float64 uniforms in [0, 1) of shape ``broadcast(keys) + (count,)``."""
    bits = random_bits(seed, agent, episode, step, purpose, count)
    return (bits >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)
