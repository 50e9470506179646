"""Vectorised Minefield Navigation Task: R independent fields of n agents each.

This is the one implementation of the MNT rules (SPEC section 1). The PettingZoo
env, the env-server node and the sweep engine all step this class; the hot path
is numpy over the leading field axis, with no Python loop over fields.

Conventions: ``x`` grows right, ``y`` grows down; bearings 0..7 with 0 = north
(y - 1), clockwise in 45 degree steps. Action ``a`` turns ``(a - 2) * 45``
degrees, then moves one cell along the new bearing.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from protocol.keyed_random import FIELD, Purpose, random_bits

N_ACTIONS = 5
N_DIRECTIONS = 8
#: (dx, dy) of each bearing: N, NE, E, SE, S, SW, W, NW.
DIRECTIONS = np.array(
    [(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)], dtype=np.int64
)


class Outcome(IntEnum):
    """An agent's status; every value but ACTIVE ends its episode."""

    ACTIVE = 0
    TARGET = 1
    MINE = 2
    COLLISION = 3
    TIMEOUT = 4


OUTCOME_NAMES = tuple(o.name.lower() for o in Outcome)

REWARD_MODES = ("immediate", "sparse")


@dataclass(frozen=True)
class MNTConfig:
    """Everything that fixes the task; named scenarios are presets of it."""

    n_agents: int = 3
    n_mines: int = 5
    size: int = 16
    max_steps: int = 30
    agent_sonar: bool = True
    reward_mode: str = "immediate"
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents}")
        if self.n_mines < 0:
            raise ValueError(f"n_mines must be >= 0, got {self.n_mines}")
        if self.size < 2:
            raise ValueError(f"size must be >= 2, got {self.size}")
        if self.n_agents + 1 + self.n_mines > self.size * self.size:
            raise ValueError(
                f"{self.n_agents} agents, a target and {self.n_mines} mines do not fit "
                f"in a {self.size}x{self.size} field"
            )
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {self.reward_mode!r}")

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

OVERRIDABLE = ("size", "n_mines", "max_steps", "agent_sonar", "reward_mode")


def scenario_config(scenario: str = "3a5m", **overrides) -> MNTConfig:
    """The named scenario with ``size``, ``n_mines``, ``max_steps``, ``agent_sonar``, ``reward_mode`` overridden."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    unknown = set(overrides) - set(OVERRIDABLE)
    if unknown:
        raise ValueError(
            f"unknown override(s) {', '.join(sorted(unknown))}; overridable: {', '.join(OVERRIDABLE)}"
        )
    base = SCENARIOS[scenario]
    name = scenario if not overrides else scenario + "+" + ",".join(f"{k}={v}" for k, v in sorted(overrides.items()))
    return replace(base, **overrides, name=name)


_SIGN_BEARING = np.array([[7, 6, 5], [0, 0, 4], [1, 2, 3]], dtype=np.int64)  # [sign(dx)+1, sign(dy)+1]


def target_bearing(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """8-way bearing from the signs of (dx, dy), not the true angle; (0, 0) maps to 0."""
    return _SIGN_BEARING[np.sign(dx) + 1, np.sign(dy) + 1]


def first_bearing(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Bearing to the target snapped to N or S (NE, NW -> N; SE, SW -> S; E, W kept)."""
    b = target_bearing(dx, dy)
    return np.where(np.isin(b, (1, 7)), 0, np.where(np.isin(b, (3, 5)), 4, b))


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


class MNTBatch:
    """R fields stepped together. Arrays have a leading field axis R, then the agent axis n.

    State (read it, do not write it): ``x``, ``y``, ``bearing``, ``status`` (R, n) with
    ``status`` an :class:`Outcome`; ``target`` (R, 2) and ``mines`` (R, m, 2) as (x, y);
    ``t`` (R,) steps taken this episode.
    """

    def __init__(self, config: MNTConfig, n_fields: int) -> None:
        if n_fields < 1:
            raise ValueError(f"n_fields must be >= 1, got {n_fields}")
        self.config = config
        self.n_fields = n_fields
        r, n, m = n_fields, config.n_agents, config.n_mines
        self.x = np.zeros((r, n), dtype=np.int64)
        self.y = np.zeros((r, n), dtype=np.int64)
        self.bearing = np.zeros((r, n), dtype=np.int64)
        self.status = np.zeros((r, n), dtype=np.int8)
        self.target = np.zeros((r, 2), dtype=np.int64)
        self.mines = np.zeros((r, m, 2), dtype=np.int64)
        self.t = np.zeros(r, dtype=np.int64)
        self._geometry = _Geometry(config.size)
        self._mine_sonar = np.zeros((N_DIRECTIONS, config.size, config.size, r), dtype=np.float32)
        self._fields = np.arange(r)[:, None]
        self._not_self = ~np.eye(n, dtype=bool)
        self._onehot = np.eye(N_DIRECTIONS, dtype=np.float32)

    @property
    def pos(self) -> np.ndarray:
        """(R, n, 2) agent cells as (x, y)."""
        return np.stack([self.x, self.y], axis=-1)

    # ----------------------------------------------------------------- reset
    def reset(self, seeds, episode) -> None:
        """Draw each field's layout from the keyed generator at (seed, episode)."""
        cfg = self.config
        n, m, size = cfg.n_agents, cfg.n_mines, cfg.size
        seeds = np.broadcast_to(np.asarray(seeds, dtype=np.int64), (self.n_fields,))
        bits = random_bits(seeds, FIELD, episode, 0, Purpose.LAYOUT, size * size)
        k = n + 1 + m  # the first k cells of a random permutation: the k smallest keys, in order
        part = np.argpartition(bits, k - 1, axis=1)[:, :k]
        cells = np.take_along_axis(part, np.argsort(np.take_along_axis(bits, part, axis=1), axis=1), axis=1)
        xy = np.stack([cells % size, cells // size], axis=-1)
        self._place(xy[:, :n], xy[:, n], xy[:, n + 1 :])

    def reset_layout(self, agents, target, mines) -> None:
        """Place given layouts: ``agents`` (R, n, 2), ``target`` (R, 2), ``mines`` (R, m, 2) as (x, y)."""
        cfg = self.config
        agents = _cells(agents, self.n_fields, "agents")
        target = _cells(target, self.n_fields, "target").reshape(self.n_fields, 2)
        mines = _cells(mines, self.n_fields, "mines")
        if agents.shape[1] != cfg.n_agents:
            raise ValueError(f"layout has {agents.shape[1]} agents, the scenario needs {cfg.n_agents}")
        if mines.shape[1] != cfg.n_mines:
            raise ValueError(f"layout has {mines.shape[1]} mines, the scenario needs {cfg.n_mines}")
        cells = np.concatenate([agents, target[:, None], mines], axis=1)
        outside = (cells < 0) | (cells >= cfg.size)
        if outside.any():
            f, k = np.argwhere(outside.any(axis=-1))[0]
            raise ValueError(f"layout cell {cells[f, k].tolist()} is outside the {cfg.size}x{cfg.size} field")
        flat = cells[..., 1] * cfg.size + cells[..., 0]
        for f in range(self.n_fields):
            uniq, counts = np.unique(flat[f], return_counts=True)
            if (counts > 1).any():
                cell = int(uniq[counts > 1][0])
                raise ValueError(
                    f"layout puts two objects (agent, target, mine) on cell {[cell % cfg.size, cell // cfg.size]}"
                )
        self._place(agents, target, mines)

    def _place(self, agents: np.ndarray, target: np.ndarray, mines: np.ndarray) -> None:
        self.x[:], self.y[:] = agents[..., 0], agents[..., 1]
        self.target[:] = target
        self.mines[:] = mines
        self.status[:] = Outcome.ACTIVE
        self.t[:] = 0
        self.bearing[:] = first_bearing(target[:, None, 0] - self.x, target[:, None, 1] - self.y)
        self._mine_sonar[:] = self._sonar_grid(mines)
        self._turn_stuck()

    def _sonar_grid(self, mines: np.ndarray) -> np.ndarray:
        """Mine sonar ``1/r`` of every cell in every absolute direction, fixed by the layout.

        Returns (8, S, S, R) float32 indexed [direction, y, x, field]. ``r`` obeys
        ``r(c) = 1`` if the neighbour of ``c`` is a mine or off the field, else
        ``1 + r(neighbour)``: one sweep per direction, rows (or columns) in the
        order that visits a neighbour before the cell itself.
        """
        size, rf = self.config.size, self.n_fields
        # Padded grids with the field axis last, so that every row slice is contiguous.
        blocked = np.ones((size + 2, size + 2, rf), dtype=bool)  # [y, x, field]; the border is off-field
        blocked[1:-1, 1:-1] = False
        if mines.shape[1]:
            blocked[mines[..., 1] + 1, mines[..., 0] + 1, self._fields] = True
        dist = np.zeros((N_DIRECTIONS, size + 2, size + 2, rf), dtype=np.int16)
        inner = slice(1, size + 1)
        for d, (dx, dy) in enumerate(DIRECTIONS.tolist()):
            # Walk rows (or columns, transposed) so that a neighbour comes before the cell.
            walk, blk, step, shift = (dist[d], blocked, dy, dx) if dy != 0 else (
                dist[d].transpose(1, 0, 2), blocked.transpose(1, 0, 2), dx, 0)
            nx = slice(1 + shift, size + 1 + shift)
            for line in range(size, 0, -1) if step > 0 else range(1, size + 1):
                walk[line, inner] = np.where(blk[line + step, nx], 1, 1 + walk[line + step, nx])
        return np.float32(1.0) / dist[:, 1:-1, 1:-1].astype(np.float32)

    # ------------------------------------------------------------- sensing
    def _turn_stuck(self) -> None:
        """Turn 180 degrees every active agent that has no feasible action."""
        stuck = self.active & self._geometry.stuck[self.x, self.y, self.bearing]
        self.bearing = np.where(stuck, (self.bearing + 4) % N_DIRECTIONS, self.bearing)

    def action_mask(self) -> np.ndarray:
        """(R, n, 5) bool of feasible actions; all False for agents that are done."""
        return self._geometry.feasible[self.x, self.y, self.bearing] & self.active[..., None]

    def observe(self) -> np.ndarray:
        """(R, n, obs_dim) float32: mine sonar, 1 - it, [agent sonar, 1 - it], relative target bearing one-hot.

        Sonar readings are left, front-left, front, front-right, right of the bearing.
        """
        size, rf = self.config.size, self.n_fields
        rel_dirs = (self.bearing[..., None] + 6 + np.arange(5)) % N_DIRECTIONS
        cell = ((self.y * size + self.x) * rf + self._fields)[..., None]
        mine = self._mine_sonar.reshape(-1).take(rel_dirs * (size * size * rf) + cell)
        parts = [mine, 1.0 - mine]
        if self.config.agent_sonar:
            agent = self._agent_sonar(rel_dirs)
            parts += [agent, 1.0 - agent]
        tb = target_bearing(self.target[:, None, 0] - self.x, self.target[:, None, 1] - self.y)
        parts.append(self._onehot[(N_DIRECTIONS + tb - self.bearing) % N_DIRECTIONS])
        return np.concatenate(parts, axis=-1, dtype=np.float32)

    def _agent_sonar(self, rel_dirs: np.ndarray) -> np.ndarray:
        """(R, n, 5) 1/r with the other standing agents (active or collided) and the edge as obstacles."""
        standing = (self.status == Outcome.ACTIVE) | (self.status == Outcome.COLLISION)
        dx = self.x[:, None, :] - self.x[:, :, None]  # (R, i, j): j seen from i
        dy = self.y[:, None, :] - self.y[:, :, None]
        adx, ady = np.abs(dx), np.abs(dy)
        k = np.maximum(adx, ady)
        seen = standing[:, None, :] & (k >= 1) & ((adx == 0) | (ady == 0) | (adx == ady))
        # Slot 0..4 (left .. right) in which agent i sees j; slots >= 5 are behind it.
        slot = (target_bearing(dx, dy) - self.bearing[..., None] + 2) % N_DIRECTIONS
        big = 2 * self.config.size
        hits = np.where(seen[..., None] & (slot[..., None] == np.arange(5)), k[..., None], big)
        agent_r = hits.min(axis=2)
        cell = (self.x * self.config.size + self.y)[..., None] * N_DIRECTIONS
        wall = self._geometry.wall.reshape(-1).take(cell + rel_dirs)
        return np.float32(1.0) / np.minimum(agent_r, wall).astype(np.float32)

    # ------------------------------------------------------------------ step
    @property
    def active(self) -> np.ndarray:
        """(R, n) bool: agents still acting this episode."""
        return self.status == Outcome.ACTIVE

    @property
    def field_done(self) -> np.ndarray:
        """(R,) bool: no agent of the field is active."""
        return ~self.active.any(-1)

    def step(self, actions) -> np.ndarray:
        """Move every active agent by its action in 0..4; return (R, n) float32 rewards.

        Agents that are done ignore their entry. An infeasible action turns the agent
        and leaves it in its cell. Outcomes are in ``status`` afterwards.
        """
        cfg = self.config
        act = np.asarray(actions)
        if act.shape != self.status.shape:
            raise ValueError(f"actions must have shape {self.status.shape}, got {act.shape}")
        if not np.issubdtype(act.dtype, np.integer):
            raise TypeError(f"actions must be integers, got dtype {act.dtype}")
        active = self.active
        out_of_range = active & ((act < 0) | (act >= N_ACTIONS))
        if out_of_range.any():
            raise ValueError(f"action {int(act[out_of_range][0])} is outside 0..{N_ACTIONS - 1}")
        act = np.where(active, act, 2)
        moves = active & self._geometry.feasible[self.x, self.y, self.bearing, act]
        self.bearing = np.where(active, (self.bearing + act - 2) % N_DIRECTIONS, self.bearing)
        self.x = np.where(moves, self.x + DIRECTIONS[self.bearing, 0], self.x)
        self.y = np.where(moves, self.y + DIRECTIONS[self.bearing, 1], self.y)
        self.t += active.any(-1)

        tx, ty = self.target[:, None, 0], self.target[:, None, 1]
        on_target = active & (self.x == tx) & (self.y == ty)
        mx, my = self.mines[:, None, :, 0], self.mines[:, None, :, 1]
        on_mine = active & ((self.x[..., None] == mx) & (self.y[..., None] == my)).any(-1)
        still = active & ~on_target & ~on_mine
        standing = still | (self.status == Outcome.COLLISION)
        same_cell = (self.x[:, :, None] == self.x[:, None, :]) & (self.y[:, :, None] == self.y[:, None, :])
        collide = still & (same_cell & self._not_self & standing[:, None, :]).any(-1)

        if cfg.reward_mode == "immediate":
            chebyshev = np.maximum(np.abs(tx - self.x), np.abs(ty - self.y))
            shaped = np.float32(1.0) / (np.float32(1.0) + chebyshev.astype(np.float32))
        else:
            shaped = np.zeros(self.status.shape, dtype=np.float32)
        reward = np.where(on_target, np.float32(1.0), np.where(on_mine | collide | ~active, np.float32(0.0), shaped))

        self.status[on_target] = Outcome.TARGET
        self.status[on_mine] = Outcome.MINE
        self.status[collide] = Outcome.COLLISION
        self.status[self.active & (self.t >= cfg.max_steps)[:, None]] = Outcome.TIMEOUT
        self._turn_stuck()
        return reward.astype(np.float32, copy=False)


def _cells(value, n_fields: int, what: str) -> np.ndarray:
    """A layout entry as an int (R, k, 2) array, with a clear error for a wrong shape."""
    arr = np.asarray(value if np.size(value) else np.zeros((n_fields, 0, 2)), dtype=np.float64)
    if arr.ndim == 2 and n_fields == 1 and what != "target":
        arr = arr[None]
    if arr.shape[-1:] != (2,) or (arr != np.round(arr)).any():
        raise ValueError(f"layout {what} must be integer [x, y] cells, got {np.asarray(value).tolist()}")
    return arr.astype(np.int64).reshape(n_fields, -1, 2)
