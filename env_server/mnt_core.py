"""Vectorised Minefield Navigation Task: R independent fields of n agents each.

This is the one implementation of the MNT rules (docs/spec.md section 1). The PettingZoo
env, the env-server node and the sweep engine all step this class; the hot path
is numpy over the leading field axis, with no Python loop over fields.

Conventions: ``x`` grows right, ``y`` grows down; bearings 0..7 with 0 = north
(y - 1), clockwise in 45 degree steps. Action ``a`` turns ``(a - 2) * 45``
degrees, then moves one cell along the new bearing.

How it is fast. An agent's *state* is ``s = cell * 8 + bearing`` (``cell = y * size + x``),
and everything the field size fixes is a lookup table built once per (size, agent sonar)
and shared by every batch:

* per state: the state after each action (turn, then move if it stays on the field),
  the 180 degree turn of a stuck state, the feasible actions, the distance to the edge
  in the five sonar slots;
* per (bearing, offset from the agent to an object), with offsets taken between linear
  codes ``x * (2 size - 1) + y``: one row of small integers, one per output float of the
  observation (see :class:`_Tables`).

An observation is one gather of such rows (every mine, the target, every other agent,
the edge), a minimum over them, and two exact float operations. Nothing is precomputed
per layout, so a reset costs little more than drawing the layout. Agents are held
agent-major internally, (n, R), so that numpy always loops over the long field axis.
Results are bit-for-bit those of the straightforward formulation (tests/test_mnt_core.py
checks them against a plain Python reference of docs/spec.md section 1).
"""

from __future__ import annotations

import functools
import numbers
from dataclasses import dataclass, field, replace

import numpy as np

from protocol.constants import N_ACTIONS, TERMINAL_OUTCOMES, Outcome
from protocol.keyed_random import FIELD, Purpose, random_bits
from protocol.options import check, option, options_of

N_DIRECTIONS = 8
#: (dx, dy) of each bearing: N, NE, E, SE, S, SW, W, NW.
DIRECTIONS = np.array(
    [(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)], dtype=np.int64
)

OUTCOME_NAMES = tuple(o.name.lower() for o in Outcome)

REWARD_MODES = ("immediate", "sparse")
#: What a collision is to the learner (docs/spec.md section 6, --collision).
COLLISION_MODES = ("terminal", "reference")


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


@dataclass(frozen=True)
class MNTConfig:
    """Everything that fixes the task; named scenarios are presets of it. Every field but ``name`` is an option."""

    n_agents: int = option(3, "agents in the field (mines and size unchanged)", min=1, default_text="the scenario's")
    n_mines: int = option(5, "mines in the field", min=0, default_text="the scenario's")
    size: int = option(16, "the field is size x size cells", min=2)
    max_steps: int = option(30, "steps per episode", min=1)
    agent_sonar: bool = option(True, "give 18-float observations without the agent sonar")
    reward_mode: str = option("sparse", "'sparse' pays 1 at the target and 0 elsewhere (the reference simulator's "
                              "default), 'immediate' also 1/(1+distance) on every other cell but a mine",
                              choices=REWARD_MODES)
    collision: str = option("reference", "'reference' (the Java simulator): a colliding move pays its ordinary "
                            "reward and is learnt bootstrapped from o', then the agent stops; 'terminal': a collision "
                            "ends the agent's episode with reward 0, not bootstrapped", choices=COLLISION_MODES)
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        for name in ("n_agents", "n_mines", "size", "max_steps"):
            value = getattr(self, name)
            if not _is_int(value):
                raise TypeError(f"{name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.agent_sonar, (bool, np.bool_)):
            raise TypeError(f"agent_sonar must be True or False, got {self.agent_sonar!r}")
        object.__setattr__(self, "agent_sonar", bool(self.agent_sonar))
        check(self)
        if self.n_agents + 1 + self.n_mines > self.size * self.size:
            raise ValueError(
                f"{self.n_agents} agents, a target and {self.n_mines} mines do not fit "
                f"in a {self.size}x{self.size} field"
            )

    @property
    def terminal_outcomes(self) -> tuple[int, ...]:
        """Outcomes a learner does not bootstrap from: target, mine, and a collision unless it is "reference"."""
        if self.collision == "terminal":
            return TERMINAL_OUTCOMES
        return tuple(o for o in TERMINAL_OUTCOMES if o != Outcome.COLLISION)

    @property
    def obs_dim(self) -> int:
        """28 floats with agent sonar, 18 without."""
        return 28 if self.agent_sonar else 18


SCENARIOS: dict[str, MNTConfig] = {
    "3a5m": MNTConfig(3, 5, name="3a5m"),
    "5a10m": MNTConfig(5, 10, name="5a10m"),
    "10a5m": MNTConfig(10, 5, name="10a5m"),
    "15a3m": MNTConfig(15, 3, name="15a3m"),
}

#: Largest field size of the table-driven core (distances are bytes; tables grow as size**2:
#: about 1 MB at 16, 22 MB at 64, 55 MB at 100).
MAX_SIZE = 253

#: The fields a run may set over its scenario's: every option of :class:`MNTConfig`.
OVERRIDABLE = tuple(f.name for f in options_of(MNTConfig))


def scenario_option():
    """The ``--scenario`` option (checked by :func:`scenario_config`, so that a bad name reads "unknown scenario")."""
    return option("3a5m", f"the MNT scenario: {', '.join(SCENARIOS)}")


def scenario_config(scenario: str = "3a5m", **overrides) -> MNTConfig:
    """The named scenario with any of :data:`OVERRIDABLE` overridden; its name lists the overrides that change it."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    unknown = set(overrides) - set(OVERRIDABLE)
    if unknown:
        raise ValueError(
            f"unknown override(s) {', '.join(sorted(unknown))}; overridable: {', '.join(OVERRIDABLE)}"
        )
    base = SCENARIOS[scenario]
    changed = sorted((k, v) for k, v in overrides.items() if getattr(base, k) != v)
    name = scenario if not changed else scenario + "+" + ",".join(f"{k}={v}" for k, v in changed)
    return replace(base, **overrides, name=name)


_SIGN_BEARING = np.array([[7, 6, 5], [0, 0, 4], [1, 2, 3]], dtype=np.int64)  # [sign(dx)+1, sign(dy)+1]
_SNAP = np.array([0, 0, 2, 4, 4, 4, 6, 0], dtype=np.int64)  # NE, NW -> N; SE, SW -> S; E, W kept


def target_bearing(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """8-way bearing from the signs of (dx, dy), not the true angle; (0, 0) maps to 0."""
    return _SIGN_BEARING[np.sign(dx) + 1, np.sign(dy) + 1]


class _Geometry:
    """Tables fixed by the field size alone, indexed [x, y, bearing, ...]."""

    def __init__(self, size: int) -> None:
        x = np.arange(size)[:, None, None, None]
        y = np.arange(size)[None, :, None, None]
        bearing = np.arange(N_DIRECTIONS)[None, None, :, None]
        turned = (bearing + np.arange(N_ACTIONS) - 2) % N_DIRECTIONS
        nx, ny = x + DIRECTIONS[turned, 0], y + DIRECTIONS[turned, 1]
        #: (S, S, 8, 5): action a from (x, y, bearing) stays on the field.
        self.feasible = (nx >= 0) & (nx < size) & (ny >= 0) & (ny < size)
        #: (S, S, 8): no action is feasible.
        self.stuck = ~self.feasible.any(-1)
        dx, dy = DIRECTIONS[:, 0], DIRECTIONS[:, 1]
        big = 2 * size
        to_x = np.where(dx > 0, size - x[..., 0], np.where(dx < 0, x[..., 0] + 1, big))
        to_y = np.where(dy > 0, size - y[..., 0], np.where(dy < 0, y[..., 0] + 1, big))
        #: (S, S, 8): cells to the first off-field cell in each absolute direction.
        self.wall = np.minimum(to_x, to_y)


#: Agents standing in the field, by status: active or collided.
_STANDING = np.array([o in (Outcome.ACTIVE, Outcome.COLLISION) for o in Outcome])
#: Outcomes as numpy scalars: comparing an array with an IntEnum member is several times slower.
_ACTIVE, _TARGET, _MINE, _COLLISION, _TIMEOUT = (np.int8(o) for o in Outcome)
_THREE, _FIVE = np.int64(3), np.int64(N_ACTIONS)

#: Sonar slot k (left .. right) of bearing b looks along absolute direction (b + 6 + k) % 8.
_SLOT_DIRS = (np.arange(N_DIRECTIONS)[:, None] + 6 + np.arange(5)) % N_DIRECTIONS


class _Tables:
    """Read-only lookup tables for one field size and sonar setting (see the module docstring).

    Observation lanes: the observation of an agent is first built as ``obs_dim``
    small integers, one per output float, as the minimum over rows of ``rows``:
    one row per object (mine, other agent, target) picked by the object's offset
    and the agent's bearing, plus one row for the field's edge picked by the
    agent's state. Sonar lanes hold a distance ``r`` (both the signal lane and
    its complement lane), target lanes hold 1 (the relative bearing) or 2; rows
    that do not speak to a lane hold the lane type's maximum there, which the
    minimum ignores. The floats are then ``offset + numerator / lane``:
    ``1 / r``, ``1 - 1 / r`` and ``-1 + 2 / {1, 2}`` = one-hot, all exact.
    """

    def __init__(self, size: int, agent_sonar: bool) -> None:
        geo = _Geometry(size)
        self.size = size
        ss = size * size
        # ---- per state s = (y * size + x) * 8 + bearing
        s = np.arange(ss * N_DIRECTIONS)
        cell, bearing = s // N_DIRECTIONS, s % N_DIRECTIONS
        x, y = cell % size, cell // size
        self.x_of, self.y_of, self.bearing_of = x, y, bearing
        #: (states + 1, 5): feasible actions; the last row (no action) is for agents that are done.
        self.feasible = np.concatenate([geo.feasible[x, y, bearing], np.zeros((1, N_ACTIONS), dtype=bool)])
        self.done_state = ss * N_DIRECTIONS
        turned = (bearing[:, None] + np.arange(N_ACTIONS) - 2) % N_DIRECTIONS
        feasible = self.feasible[:-1]
        nx = np.where(feasible, x[:, None] + DIRECTIONS[turned, 0], x[:, None])
        ny = np.where(feasible, y[:, None] + DIRECTIONS[turned, 1], y[:, None])
        #: (states * 5,): state after action a (turn, then move if feasible); index s * 5 + a.
        self.next = ((ny * size + nx) * N_DIRECTIONS + turned).reshape(-1)
        stuck = geo.stuck[x, y, bearing]
        #: (states,): the state turned 180 degrees if it has no feasible action.
        self.unstuck = np.where(stuck, cell * N_DIRECTIONS + (bearing + 4) % N_DIRECTIONS, s)

        # ---- offsets between codes x * w + y; the sentinel code lies beyond every real offset
        w = 2 * size - 1
        self.code_w = w
        maxcode = (size - 1) * w + (size - 1)
        self.maxcode = maxcode
        self.sentinel = 2 * maxcode + 1
        span = 3 * maxcode + 2  # offsets -maxcode .. 2 * maxcode + 1
        off = np.arange(span) - maxcode
        real = off <= maxcode
        dx = np.where(real, np.floor_divide(off + (size - 1), w), 0)
        dy = np.where(real, off - dx * w, 0)  # off = dx * w + dy, |dy| <= size - 1
        on_ray = real & ((dx == 0) | (dy == 0) | (np.abs(dx) == np.abs(dy))) & (off != 0)
        cheb = np.maximum(np.abs(dx), np.abs(dy))
        absolute = target_bearing(dx, dy)  # (span,)
        #: (states,): the code of the state's cell.
        self.code = x * w + y
        #: (states,): add an object's code to get the index of its offset from the state.
        self.base0 = maxcode - self.code
        #: (states,): the same per bearing: index into tables of shape (8 * span, ...).
        self.base = bearing * span + self.base0
        #: (S * S,): ``base0`` of each cell (the same for its 8 states).
        self.cell_base0 = self.base0[:: N_DIRECTIONS].copy()
        #: (span,): first bearing towards a target at that offset (snapped to N or S).
        self.first = _SNAP[absolute]
        one = np.float32(1.0)
        #: Reward of an agent at the offset from the target (its own offset is 0): per reward mode.
        self.reward = {
            "immediate": one / (one + np.where(real, cheb, 0).astype(np.float32)),
            "sparse": (off == 0).astype(np.float32),
        }

        # ---- observation lanes
        n_sonar = 2 if agent_sonar else 1
        self.obs_dim = 10 * n_sonar + N_DIRECTIONS
        width = 32  # lanes per row, padded: numpy gathers 32-byte rows fastest
        self.lane_dtype = np.uint8  # distances up to size <= MAX_SIZE; 255 is neutral
        neutral = np.iinfo(self.lane_dtype).max
        slot = (absolute[None, :] - np.arange(N_DIRECTIONS)[:, None] + 2) % N_DIRECTIONS  # (8, span)
        ray = np.full((N_DIRECTIONS, span, 5), neutral, dtype=self.lane_dtype)
        for k in range(5):
            hit = on_ray[None, :] & (slot == k)
            ray[:, :, k] = np.where(hit, cheb[None, :], neutral)
        ray = ray.reshape(N_DIRECTIONS * span, 5)
        n_rows = 8 * span
        #: Row offsets of the four parts of ``rows``: mines, agents, target (by offset), edge (by state).
        #: Every part is indexed by ``base[s] + code``: the edge part is an object of code ``part_edge``
        #: present in every field, which works because ``base`` differs for every state.
        self.part_mine, self.part_agent, self.part_target, self.part_edge = 0, n_rows, 2 * n_rows, 3 * n_rows
        rows = np.full((4 * n_rows, width), neutral, dtype=self.lane_dtype)
        rows[0:n_rows, 0:5] = rows[0:n_rows, 5:10] = ray
        if agent_sonar:
            rows[n_rows : 2 * n_rows, 10:15] = rows[n_rows : 2 * n_rows, 15:20] = ray
        rel = (N_DIRECTIONS + absolute[None, :] - np.arange(N_DIRECTIONS)[:, None]) % N_DIRECTIONS
        hot = rel.reshape(-1, 1) == np.arange(N_DIRECTIONS)
        rows[2 * n_rows : 3 * n_rows, 10 * n_sonar : self.obs_dim] = np.where(hot, 1, 2)
        edge = geo.wall[x[:, None], y[:, None], _SLOT_DIRS[bearing]]  # (states, 5)
        at = 3 * n_rows + self.base
        for q in range(n_sonar):
            rows[at, 10 * q : 10 * q + 5] = rows[at, 10 * q + 5 : 10 * q + 10] = edge
        self.rows = rows
        #: (states,): an agent's code as an object of ``rows`` (agent part); the sentinel for one off the field.
        self.agent_code = self.code + self.part_agent
        self.agent_sentinel = self.sentinel + self.part_agent
        numerator = np.array(([1.0] * 5 + [-1.0] * 5) * n_sonar + [2.0] * N_DIRECTIONS, dtype=np.float32)
        offset = np.array(([0.0] * 5 + [1.0] * 5) * n_sonar + [-1.0] * N_DIRECTIONS, dtype=np.float32)
        self.numerator, self.offset = numerator, offset
        for value in [*vars(self).values(), *self.reward.values()]:
            if isinstance(value, np.ndarray):
                value.flags.writeable = False


@functools.lru_cache(maxsize=16)
def _tables(size: int, agent_sonar: bool) -> _Tables:
    return _Tables(size, agent_sonar)


#: Up to this many fields, ``observe`` converts lanes to floats in two numpy calls instead of four.
_SMALL = 16

#: Bytes of gathered observation lanes per chunk of fields in ``observe``.
_OBSERVE_LANES = 1 << 20

#: Fields per call when drawing layout bits (keeps each call's arrays in the CPU cache).
_BITS_CHUNK = 128


def _layout_cells(seeds: np.ndarray, episode, size: int, k: int, purpose: Purpose = Purpose.LAYOUT) -> np.ndarray:
    """(R, k) the first k cells of each field's keyed random permutation: the k smallest keys, in order.

    Equal to ``argsort(bits)[:, :k]`` on distinct keys. The k smallest are found
    on the upper 32 bits; fields where those tie at the boundary (about one in
    10^4 resets of 1000 fields) take the exact 64-bit path.
    """
    r = seeds.shape[0]
    episode = np.broadcast_to(np.asarray(episode, dtype=np.int64), (r,))
    cells = np.empty((r, k), dtype=np.int64)
    for lo in range(0, r, _BITS_CHUNK):
        hi_ = min(r, lo + _BITS_CHUNK)
        bits = random_bits(seeds[lo:hi_], FIELD, episode[lo:hi_], 0, purpose, size * size)
        top = (bits >> np.uint64(32)).astype(np.uint32)
        threshold = np.partition(top, k - 1, axis=1)[:, k - 1 : k]
        flat = np.flatnonzero(top <= threshold)
        if flat.size == (hi_ - lo) * k:  # every field has exactly k candidates
            part = (flat % (size * size)).reshape(-1, k)
        else:
            part = np.argpartition(bits, k - 1, axis=1)[:, :k]
        keys = np.take_along_axis(bits, part, axis=1)
        cells[lo:hi_] = np.take_along_axis(part, np.argsort(keys, axis=1, kind="stable"), axis=1)
    return cells


class MNTBatch:
    """R fields stepped together. Arrays have a leading field axis R, then the agent axis n.

    State (read it, do not write it): ``x``, ``y``, ``bearing``, ``status`` (R, n) with
    ``status`` an :class:`Outcome`; ``target`` (R, 2) and ``mines`` (R, m, 2) as (x, y);
    ``t`` (R,) steps taken this episode. ``status`` and ``t`` are updated in place;
    ``x``, ``y``, ``bearing`` are new arrays after every step.

    Internally agents are held agent-major, (n, R), so that every numpy operation
    runs over the long field axis.
    """

    def __init__(self, config: MNTConfig, n_fields: int, compiled: bool = True) -> None:
        """``compiled``: step and observe by the compiled kernel where learners take its compiled step
        (agent_node.kernel.step_module; the same bits); False: always by the numpy code here, the reference."""
        if not _is_int(n_fields) or n_fields < 1:
            raise ValueError(f"n_fields must be an integer >= 1, got {n_fields!r}")
        if config.size > MAX_SIZE:
            raise ValueError(f"field size {config.size} is above {MAX_SIZE}, the largest MNTBatch supports")
        self.config = config
        self.n_fields = n_fields = int(n_fields)
        r, n, m = n_fields, config.n_agents, config.n_mines
        self.status = np.zeros((r, n), dtype=np.int8)
        self.target = np.zeros((r, 2), dtype=np.int64)
        self.mines = np.zeros((r, m, 2), dtype=np.int64)
        self.t = np.zeros(r, dtype=np.int64)
        tab = self._tab = _tables(config.size, config.agent_sonar)
        self._reward = tab.reward[config.reward_mode]
        self._collision_pays = config.collision == "reference"
        ss = config.size * config.size
        self._s = np.zeros((n, r), dtype=np.int64)  # agent states (cell * 8 + bearing), agent-major
        self._status = np.zeros((n, r), dtype=np.int8)  # ``status``, agent-major
        self._field_base = np.arange(r) * ss
        #: (R * S * S,) int8: 0 empty, 1 target, 2 mine (the outcome of stepping on the cell).
        self._kind = np.zeros(r * ss, dtype=np.int8)
        #: (R * S * S,) float32: the reward of a cell unless the agent collides there (0 on a mine).
        self._pay = np.zeros(r * ss, dtype=np.float32)
        self._any_active = np.zeros(r, dtype=bool)  # some agent of the field is active
        self._steps = 0  # steps since the reset: a bound on t.max()
        self._target_code = np.zeros(r, dtype=np.int64)
        #: Object codes (plus their part of ``rows``): mines, the target, the agents, the edge.
        n_objects = m + 1 + (n if config.agent_sonar else 0) + 1
        self._codes = np.zeros((n_objects, r), dtype=np.int64)
        self._codes[-1] = tab.part_edge
        self._rows = np.zeros((n_objects, r, n), dtype=np.int64)
        self._chunk = chunk = max(1, min(r, _OBSERVE_LANES // (n_objects * n * tab.rows.shape[1])))
        self._lanes = np.zeros((n_objects, chunk, n, tab.rows.shape[1]), dtype=tab.lane_dtype)
        self._least = np.zeros((chunk, n, tab.rows.shape[1]), dtype=tab.lane_dtype)
        self._xyb = None  # (x, y, bearing) of the current state, made when first read
        self._numerator = np.ascontiguousarray(np.broadcast_to(tab.numerator, (chunk, n, tab.obs_dim)))
        self._offset = np.ascontiguousarray(np.broadcast_to(tab.offset, (chunk, n, tab.obs_dim)))
        self._off_field = (-1 - np.arange(n))[:, None]  # distinct non-cells for agents not standing
        #: (n, R): the cell of an agent stopped by a collision, else its non-cell.
        self._stopped = np.repeat(self._off_field, r, axis=1)
        self._not_self = ~np.eye(n, dtype=bool)[:, :, None]
        from agent_node import kernel  # the compiled step, when in use (agent_node/_kernel_mnt.h)

        self._c = kernel.step_module() if compiled and n <= 256 and tab.obs_dim <= 64 else None

    def _xyb_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._xyb is None:
            tab, s = self._tab, self._s.T
            self._xyb = (tab.x_of[s], tab.y_of[s], tab.bearing_of[s])
        return self._xyb

    @property
    def x(self) -> np.ndarray:
        """(R, n) agent columns (a new array after every step)."""
        return self._xyb_arrays()[0]

    @property
    def y(self) -> np.ndarray:
        """(R, n) agent rows (a new array after every step)."""
        return self._xyb_arrays()[1]

    @property
    def bearing(self) -> np.ndarray:
        """(R, n) agent bearings 0..7 (a new array after every step)."""
        return self._xyb_arrays()[2]

    @property
    def pos(self) -> np.ndarray:
        """(R, n, 2) agent cells as (x, y)."""
        return np.stack([self.x, self.y], axis=-1)

    # ----------------------------------------------------------------- reset
    def reset(self, seeds, episode, purpose: Purpose = Purpose.LAYOUT) -> None:
        """Draw each field's layout from the keyed generator at (seed, episode) (``purpose``: a training
        layout, or ``Purpose.EVAL_LAYOUT`` for greedy evaluation's own stream)."""
        cfg = self.config
        n, size = cfg.n_agents, cfg.size
        seeds = np.asarray(seeds, dtype=np.int64)
        if seeds.size not in (1, self.n_fields) or seeds.ndim > 1:
            raise ValueError(f"seeds must be one integer or one per field ({self.n_fields}), got shape {seeds.shape}")
        seeds = np.broadcast_to(seeds.reshape(-1), (self.n_fields,))
        cells = _layout_cells(seeds, episode, size, n + 1 + cfg.n_mines, purpose)
        self._place_cells(cells[:, :n], cells[:, n], cells[:, n + 1 :])

    def reset_layout(self, agents, target, mines) -> None:
        """Place given layouts: ``agents`` (R, n, 2), ``target`` (R, 2), ``mines`` (R, m, 2) as (x, y)."""
        cfg = self.config
        agents = _cells(agents, self.n_fields, "agents")
        target = _cells(target, self.n_fields, "target")
        mines = _cells(mines, self.n_fields, "mines")
        if target.shape[1] != 1:
            raise ValueError(f"layout target must be one [x, y] cell per field, got {target.shape[1]}")
        if agents.shape[1] != cfg.n_agents:
            raise ValueError(f"layout has {agents.shape[1]} agents, the scenario needs {cfg.n_agents}")
        if mines.shape[1] != cfg.n_mines:
            raise ValueError(f"layout has {mines.shape[1]} mines, the scenario needs {cfg.n_mines}")
        cells = np.concatenate([agents, target, mines], axis=1)
        outside = (cells < 0) | (cells >= cfg.size)
        if outside.any():
            f, k = np.argwhere(outside.any(axis=-1))[0]
            raise ValueError(f"layout cell {cells[f, k].tolist()} is outside the {cfg.size}x{cfg.size} field")
        flat = cells[..., 1] * cfg.size + cells[..., 0]
        ordered = np.sort(flat, axis=1)
        twice = ordered[:, 1:] == ordered[:, :-1]
        if twice.any():
            f, k = np.argwhere(twice)[0]
            cell = int(ordered[f, k])
            raise ValueError(
                f"layout puts two objects (agent, target, mine) on cell {[cell % cfg.size, cell // cfg.size]}"
            )
        n = cfg.n_agents
        self._place_cells(flat[:, :n], flat[:, n], flat[:, n + 1 :])

    def _place_cells(self, agents: np.ndarray, target: np.ndarray, mines: np.ndarray) -> None:
        """Start an episode with agents (R, n), target (R,) and mines (R, m) given as cells y * size + x."""
        tab, size = self._tab, self.config.size
        m = self.config.n_mines
        self.target[:, 0], self.target[:, 1] = target % size, target // size
        self.mines[..., 0], self.mines[..., 1] = mines % size, mines // size
        self.t[:] = 0
        self._status.fill(Outcome.ACTIVE)
        w = tab.code_w
        self._target_code[:] = self.target[:, 0] * w + self.target[:, 1]
        cells = agents.T  # (n, R)
        codes = cells % size * w + cells // size
        first = tab.first[self._target_code - codes + tab.maxcode]
        self._s = np.ascontiguousarray(tab.unstuck[cells * N_DIRECTIONS + first])  # changed in place when compiled
        self._codes[:m] = (self.mines[..., 0] * w + self.mines[..., 1]).T + tab.part_mine
        self._codes[m] = self._target_code + tab.part_target
        self._kind.fill(0)
        self._kind[self._field_base + target] = Outcome.TARGET
        pay = self._pay.reshape(self.n_fields, -1)
        self._reward.take(tab.cell_base0 + self._target_code[:, None], out=pay)
        if m:
            on_mine = (self._field_base[:, None] + mines).reshape(-1)
            self._kind[on_mine] = Outcome.MINE
            self._pay[on_mine] = 0.0
        self._any_active.fill(True)
        self._steps = 0
        self._stopped[...] = self._off_field
        self._publish()

    def _publish(self) -> None:
        """Refresh the public field-major state from the agent-major one."""
        self.status[...] = self._status.T
        self._xyb = None

    # ------------------------------------------------------------- sensing
    def feasible_mask(self) -> np.ndarray:
        """(R, n, 5) bool: the actions that stay on the field from each agent's cell and bearing, whatever its status.

        This is the next-state mask a learner bootstraps over after a time-out;
        ``action_mask()`` is this mask for active agents and all False for the others.
        """
        return self._tab.feasible[self._s.T]

    def action_mask(self) -> np.ndarray:
        """(R, n, 5) bool of feasible actions; all False for agents that are done."""
        tab = self._tab
        return tab.feasible[np.where(self._status == _ACTIVE, self._s, tab.done_state).T]

    def sense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`observe`, :meth:`feasible_mask` and the action mask (the feasible actions of active agents, as
        :meth:`action_mask`), in one call when compiled."""
        if self._c is None:
            feasible = self.feasible_mask()
            return self.observe(), feasible, feasible & self.active[..., None]
        feasible, mask = (np.empty((self.n_fields, self.config.n_agents, N_ACTIONS), dtype=bool) for _ in range(2))
        return self._observe_compiled(feasible, mask), feasible, mask

    def observe(self) -> np.ndarray:
        """(R, n, obs_dim) float32: mine sonar, 1 - it, [agent sonar, 1 - it], relative target bearing one-hot.

        Sonar readings are left, front-left, front, front-right, right of the bearing.
        """
        tab, cfg = self._tab, self.config
        if self._c is not None:
            return self._observe_compiled(None, None)
        s, codes, rows, lanes = self._s, self._codes, self._rows, self._lanes
        if cfg.agent_sonar:
            # Agents standing in the field (active or collided) are obstacles; others are not.
            standing = _STANDING[self._status]
            codes[cfg.n_mines + 1 : -1] = np.where(standing, tab.agent_code[s], tab.agent_sentinel)
        # Written agent-major, gathered field-major.
        np.add(codes[:, None, :], tab.base[s], out=rows.transpose(0, 2, 1))
        chunk = self._chunk  # fields at a time, so that the gathered lanes stay in the CPU cache
        if chunk == self.n_fields:
            tab.rows.take(rows, axis=0, out=lanes, mode="clip")  # indices are in range by construction
            least = np.minimum.reduce(lanes, axis=0, out=self._least)[..., : tab.obs_dim]
            if self.n_fields <= _SMALL:  # fewer calls; the same float operations
                out = np.divide(self._numerator, least)
                out += self._offset
                return out
            out = np.empty((self.n_fields, cfg.n_agents, tab.obs_dim), dtype=np.float32)
            np.copyto(out, least)
            np.divide(self._numerator, out, out=out)
            np.add(out, self._offset, out=out)
            return out
        out = np.empty((self.n_fields, cfg.n_agents, tab.obs_dim), dtype=np.float32)
        for lo in range(0, self.n_fields, chunk):
            hi = min(self.n_fields, lo + chunk)
            c = hi - lo
            part = lanes[:, :c]
            # Indices are in range by construction; "clip" lets numpy gather straight into ``part``.
            tab.rows.take(rows[:, lo:hi], axis=0, out=part, mode="clip")
            least = np.minimum.reduce(part, axis=0, out=self._least[:c])  # (c, n, lanes)
            view = out[lo:hi]
            np.copyto(view, least[..., : tab.obs_dim])
            np.divide(self._numerator[:c], view, out=view)
            np.add(view, self._offset[:c], out=view)
        return out

    def _observe_compiled(self, feasible: np.ndarray | None, mask: np.ndarray | None) -> np.ndarray:
        """:meth:`observe` by the compiled kernel; with ``feasible`` and ``mask`` (R, n, 5), :meth:`feasible_mask` and
        the action mask into them."""
        tab, cfg = self._tab, self.config
        out = np.empty((self.n_fields, cfg.n_agents, tab.obs_dim), dtype=np.float32)
        self._c.mnt_observe(self._s, self._status, self._codes, tab.base, tab.rows,
                            tab.agent_code if cfg.agent_sonar else None, tab.agent_sentinel, cfg.n_mines, _STANDING,
                            tab.numerator, tab.offset, out, None if feasible is None else tab.feasible, feasible, mask)
        return out

    # ------------------------------------------------------------------ step
    @property
    def active(self) -> np.ndarray:
        """(R, n) bool: agents still acting this episode."""
        return self.status == _ACTIVE

    @property
    def field_done(self) -> np.ndarray:
        """(R,) bool: no agent of the field is active."""
        return ~self._any_active

    def step(self, actions) -> np.ndarray:
        """Move every active agent by its action in 0..4; return (R, n) float32 rewards.

        Agents that are done ignore their entry. An infeasible action turns the agent
        and leaves it in its cell. Outcomes are in ``status`` afterwards. An agent left
        with no feasible action (a corner, facing outward diagonally) is turned 180
        degrees, if it is still active or has just timed out.
        """
        act = np.asarray(actions)
        if act.shape != self.status.shape:
            raise ValueError(f"actions must have shape {self.status.shape}, got {act.shape}")
        if act.dtype.kind not in "iu":
            raise TypeError(f"actions must be integers, got dtype {act.dtype}")
        if self._c is not None:
            return self._advance_compiled(np.ascontiguousarray(act, dtype=np.int64))
        act = act.T
        # One test for both ends: as unsigned, negative actions are huge.
        if act.size and act.view(f"u{act.dtype.itemsize}").max() >= N_ACTIONS:
            active = self._status == _ACTIVE
            out_of_range = active & ((act < 0) | (act >= N_ACTIONS))
            if out_of_range.any():
                raise ValueError(f"action {int(act[out_of_range][0])} is outside 0..{N_ACTIONS - 1}")
            act = np.where(active, act, 2)  # done agents' entries are ignored, whatever they are
        if act.dtype != np.int64:
            act = act.astype(np.int64)  # e.g. uint64 + int64 would give float indices
        return self._advance(act)

    def _advance_compiled(self, act: np.ndarray) -> np.ndarray:
        """``step`` by the compiled kernel: ``_advance`` and ``_publish`` in one call, actions (R, n) int64."""
        cfg, tab = self.config, self._tab
        self._steps += 1
        reward = np.empty((self.n_fields, cfg.n_agents), dtype=np.float32)
        self._c.mnt_step(act, self._s, self._status, self.t, self._any_active, self._stopped, self._kind, self._pay,
                         tab.next, tab.unstuck, cfg.size * cfg.size, self._collision_pays,
                         cfg.max_steps if self._steps >= cfg.max_steps else 0,
                         (int(Outcome.ACTIVE), int(Outcome.COLLISION), int(Outcome.TIMEOUT)), self.status, reward)
        self._xyb = None
        return reward

    def _advance(self, act: np.ndarray) -> np.ndarray:
        """``step`` on checked actions, agent-major (n, R), every entry in 0..4."""
        cfg, tab = self.config, self._tab
        status = self._status
        active = status == _ACTIVE
        s = self._s
        moved = np.where(active, tab.next[s * _FIVE + act], s)
        cell = moved >> _THREE
        self.t += self._any_active

        at = cell if self.n_fields == 1 else cell + self._field_base
        kind = self._kind[at]  # 1 target, 2 mine, 0 neither
        reward = self._pay[at]
        still = (kind == _ACTIVE) & active
        # Collisions: an active agent on a cell with another agent still standing in the field
        # (agents on the target or a mine are not standing: they get cells of their own).
        where = np.where(still, cell, self._stopped)  # collided agents keep their cell there
        same = where[:, None, :] == where[None, :, :]  # (n, n, R)
        collide = np.logical_or.reduce(same & self._not_self, 1)
        np.copyto(status, np.where(collide, _COLLISION, kind), where=active)
        np.copyto(self._stopped, where, where=collide)
        # Paid: active and not colliding (0 on a mine already); with collision "reference" a collided move pays too.
        reward *= active if self._collision_pays else active > collide

        # An agent with no feasible action turns 180 degrees before it is observed: an active one,
        # and one that times out now (its next observation is what a learner bootstraps from).
        turn = status == _ACTIVE
        self._any_active = np.logical_or.reduce(turn, 0)
        self._steps += 1
        if self._steps >= cfg.max_steps:
            timeout = turn & (self.t >= cfg.max_steps)
            if timeout.any():
                status[timeout] = _TIMEOUT
                self._any_active = np.logical_or.reduce(status == _ACTIVE, 0)
        self._s = np.where(turn, tab.unstuck[moved], moved)
        self._publish()
        return np.ascontiguousarray(reward.T)


def _cells(value, n_fields: int, what: str) -> np.ndarray:
    """A layout entry as an int (R, k, 2) array, with a clear error for a wrong shape."""
    try:
        arr = np.asarray(value if np.size(value) else np.zeros((n_fields, 0, 2)), dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"layout {what} must be integer [x, y] cells, got {value!r}") from None
    if arr.ndim == 1 and what == "target":
        arr = arr[None]
    if arr.ndim == 2 and n_fields == 1:
        arr = arr[None]
    if arr.shape[-1:] != (2,) or arr.size % (2 * n_fields) or not np.isfinite(arr).all() or (arr != np.round(arr)).any():
        raise ValueError(f"layout {what} must be integer [x, y] cells, got {np.asarray(value).tolist()}")
    return arr.astype(np.int64).reshape(n_fields, -1, 2)
