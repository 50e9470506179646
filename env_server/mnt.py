"""PettingZoo ``ParallelEnv`` over one MNT field, served by the vectorised core.

``parallel_env(scenario="3a5m", **overrides)`` builds it. The rules live in
:mod:`env_server.mnt_core` only: this class is an :class:`MNTBatch` with one
field, plus the PettingZoo dictionaries and input checks.

Seeds and episodes. The layout of an episode is the one
``MNTBatch.reset([seed], episode)`` draws, a pure function of (seed, episode):

* ``reset(seed=s)`` starts episode 0 of seed ``s``; each later ``reset()``
  without a seed takes the next episode (1, 2, ...) of the same seed;
* ``reset(seed=s, options={"episode": k})`` (or ``options={"episode": k}``
  alone, keeping the current seed) jumps to episode ``k``; the count goes on
  from there;
* ``options={"layout": {"agents": [[x, y], ...], "target": [x, y], "mines": [[x, y], ...]}}``
  places that layout instead of drawing one (first bearings as docs/spec.md section 1 says); it
  still uses up an episode number, so a following ``reset()`` draws the next one;
* a ``reset()`` before any seed was given picks a seed from OS entropy, as
  Gymnasium does; read it back from ``env.episode_seed``.

Other option keys are ignored (PettingZoo's API test passes one).

Per step: observations are float32 views into one array made for that step;
``infos[agent]`` holds ``action_mask`` (int8, 5) and ``outcome`` (``active``,
``target``, ``mine``, ``collision``, ``timeout``). Target, mine and collision
are terminations, a time-out a truncation; an agent that ended leaves
``env.agents`` after the step that reports it. Actions must be Python or numpy
integers in 0..4, one for every agent in ``env.agents`` and no other; an
infeasible action (masked out) is legal and turns the agent in place.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping

import numpy as np
from gymnasium import logger, spaces
from pettingzoo import ParallelEnv

from env_server.mnt_core import N_ACTIONS, OUTCOME_NAMES, MNTBatch, MNTConfig, scenario_config

__all__ = ["MNTParallelEnv", "parallel_env"]

_ENDS = (False, True, True, True, False)  # terminated, by status: target, mine, collision
_CUTS = (False, False, False, False, True)  # truncated: timeout


def parallel_env(scenario: str = "3a5m", render_mode: str | None = None, **overrides) -> "MNTParallelEnv":
    """The MNT ParallelEnv of a named scenario; overrides: size, n_mines, max_steps, agent_sonar, reward_mode."""
    return MNTParallelEnv(scenario_config(scenario, **overrides), render_mode=render_mode)


def _is_action(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


class MNTParallelEnv(ParallelEnv):
    """n agents ``agent_0 .. agent_{n-1}`` on one field; see the module docstring for seeds."""

    metadata = {"name": "mnt_v0", "render_modes": ["ansi", "rgb_array", "human"], "is_parallelizable": True}

    def __init__(self, config: MNTConfig, render_mode: str | None = None) -> None:
        if not isinstance(config, MNTConfig):
            raise TypeError(f"config must be an MNTConfig, got {type(config).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self._batch = MNTBatch(config, 1)
        n = config.n_agents
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agent_name_mapping = {name: i for i, name in enumerate(self.possible_agents)}
        self.observation_spaces = {
            name: spaces.Box(0.0, 1.0, (config.obs_dim,), np.float32) for name in self.possible_agents
        }
        self.action_spaces = {name: spaces.Discrete(N_ACTIONS) for name in self.possible_agents}
        self.agents: list[str] = []
        self.episode_seed: int | None = None
        self.episode = -1
        self._actions = np.full((n, 1), 2, dtype=np.int64)  # agent-major, as MNTBatch keeps agents
        self._live = [False] * n

    # ------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> spaces.Box:
        try:
            return self.observation_spaces[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents are {', '.join(self.possible_agents)}") from None

    def action_space(self, agent: str) -> spaces.Discrete:
        try:
            return self.action_spaces[agent]
        except KeyError:
            raise ValueError(f"unknown agent {agent!r}; agents are {', '.join(self.possible_agents)}") from None

    @property
    def batch(self) -> MNTBatch:
        """The one-field core that holds the state (read it, do not step it)."""
        return self._batch

    # -------------------------------------------------------------- reset
    def reset(self, seed: int | None = None, options: dict | None = None):
        if options is not None and not isinstance(options, Mapping):
            raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
        options = options or {}
        episode = options.get("episode")
        if episode is not None and (not _is_action(episode) or episode < 0):
            raise ValueError(f"options['episode'] must be an integer >= 0, got {episode!r}")
        if seed is not None:
            if not _is_action(seed) or not -(2**63) <= seed < 2**63:
                raise ValueError(f"seed must be a 64-bit integer, got {seed!r}")
            new_seed, last = int(seed), -1
        elif self.episode_seed is None:
            new_seed, last = int(np.random.SeedSequence().entropy % 2**63), -1
        else:
            new_seed, last = self.episode_seed, self.episode
        new_episode = int(episode) if episode is not None else last + 1
        layout = options.get("layout")
        if layout is not None:  # checked in full before anything changes
            if not isinstance(layout, Mapping) or set(layout) != {"agents", "target", "mines"}:
                got = sorted(layout) if isinstance(layout, Mapping) else type(layout).__name__
                raise ValueError(f"options['layout'] must have exactly the keys agents, target, mines; got {got}")
            self._batch.reset_layout(layout["agents"], layout["target"], layout["mines"])
        else:
            self._batch.reset(new_seed, new_episode)
        self.episode_seed, self.episode = new_seed, new_episode
        self.agents = self.possible_agents[:]
        self._live = [True] * self.config.n_agents
        obs = self._batch.observe()[0]
        mask = self._batch.action_mask()[0].view(np.int8)
        names = self.possible_agents
        observations = {name: obs[i] for i, name in enumerate(names)}
        infos = {name: {"action_mask": mask[i], "outcome": "active"} for i, name in enumerate(names)}
        return observations, infos

    # --------------------------------------------------------------- step
    def step(self, actions: dict):
        if not self.agents:
            if self.episode < 0:
                raise RuntimeError("step() before reset(): call reset() first")
            raise RuntimeError("the episode is over (no agent is active): call reset() first")
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions must be a dict of agent name -> action, got {type(actions).__name__}")
        live, index, buf = self._live, self.agent_name_mapping, self._actions
        for name, action in actions.items():
            i = index.get(name)
            if i is None or not live[i]:
                self._bad_names(actions)
            if type(action) is not int and not _is_action(action):
                raise TypeError(
                    f"action for {name} must be an integer in 0..{N_ACTIONS - 1}, got {type(action).__name__} {action!r}"
                )
            if not 0 <= action < N_ACTIONS:
                raise ValueError(f"action for {name} is {action}, outside 0..{N_ACTIONS - 1}")
            buf[i, 0] = action
        agents = self.agents
        if len(actions) != len(agents):
            missing = [name for name in agents if name not in actions]
            raise ValueError(f"no action for active agent(s) {', '.join(missing)}")

        batch = self._batch
        rewards = batch._advance(buf)[0].tolist()  # the actions are checked above
        obs = batch.observe()[0]
        mask = batch.action_mask()[0].view(np.int8)
        status = batch.status[0].tolist()
        observations, rew, terminated, truncated, infos = {}, {}, {}, {}, {}
        still = []
        for name in agents:
            i = index[name]
            st = status[i]
            observations[name] = obs[i]
            rew[name] = rewards[i]
            terminated[name] = _ENDS[st]
            truncated[name] = _CUTS[st]
            infos[name] = {"action_mask": mask[i], "outcome": OUTCOME_NAMES[st]}
            if st:
                live[i] = False
            else:
                still.append(name)
        self.agents = still
        if self.render_mode == "human":
            print(self.render_text())
        return observations, rew, terminated, truncated, infos

    def _bad_names(self, actions: Mapping) -> None:
        unknown = [repr(k) for k in actions if k not in self.agent_name_mapping]
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {', '.join(unknown)}; agents are {', '.join(self.possible_agents)}")
        done = [k for k in actions if not self._live[self.agent_name_mapping[k]]]
        raise ValueError(f"actions for agent(s) that are done this episode: {', '.join(done)}")

    # ------------------------------------------------------------- render
    def render_text(self, ascii_only: bool = False) -> str:
        """The field as text (see :func:`env_server.render.text`)."""
        from env_server import render

        return render.text(self._batch, 0, title=self._title(), ascii_only=ascii_only)

    def _title(self) -> str:
        return f"{self.config.name}  seed {self.episode_seed}  episode {self.episode}"

    def render(self):
        if self.render_mode is None:
            logger.warn("render() called without a render_mode; pass render_mode='ansi' or 'rgb_array'")
            return None
        if self.episode < 0:
            raise RuntimeError("render() before reset(): call reset() first")
        if self.render_mode == "rgb_array":
            from env_server import render

            return render.rgb_array(self._batch, 0, title=self._title())
        text = self.render_text()
        if self.render_mode == "human":
            print(text)
            return None
        return text

    def close(self) -> None:
        pass
