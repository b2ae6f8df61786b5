"""PettingZoo adapter: ``sim.parallel_env(name, **kwargs) -> ParallelEnv``.

One environment (B = 1) of the batched core behind PettingZoo's Parallel API,
with mpe2's agent names, per-agent observation spaces (prey in predator-prey
get their own, shorter, observation as in mpe2), Discrete(5) or
Box(0, 1, (5,)) actions, and truncation of every agent after ``max_cycles``.

``infos[agent]`` holds ``malicious`` (bool) and ``attack`` (the AttackConfig or
None) — for evaluation only, never in the observation — and ``collisions`` (int), plus ``true_obs`` (float32 array) when
the communication path is active (an attack or sensor noise is configured), in ``reset()``'s infos as in ``step()``'s.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sim.attacks import AttackConfig, attack_from_dict
from sim.comm import Fusion
from sim.env import make_env

__all__ = ["SwarmParallelEnv", "parallel_env"]

_NO_LIMIT = 2**62


class SwarmParallelEnv(ParallelEnv):
    """PettingZoo ParallelEnv over one :class:`sim.env.VecEnv` (see module docstring)."""

    metadata = {"render_modes": [], "is_parallelizable": True, "name": "swarmguard"}

    def __init__(
        self,
        name: str,
        *,
        n_agents: int | None = None,
        max_cycles: int = 25,
        continuous_actions: bool = False,
        attack: AttackConfig | Mapping[str, Any] | None = None,
        fusion: Fusion | None = None,
        sensor_noise: float = 0.0,
        device: torch.device | str = "cpu",
        render_mode: str | None = None,
        **scenario_kwargs: Any,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} is not supported (only None)")
        if not isinstance(max_cycles, int) or isinstance(max_cycles, bool) or max_cycles < 1:
            raise ValueError(f"max_cycles must be an int >= 1, got {max_cycles!r}")
        if isinstance(attack, Mapping):
            attack = attack_from_dict(attack)
        self.render_mode = None
        self.max_cycles = max_cycles
        self.continuous_actions = bool(continuous_actions)
        self._env = make_env(
            name,
            n_envs=1,
            n_agents=n_agents,
            max_cycles=_NO_LIMIT,  # truncation is handled here, from self.max_cycles
            continuous_actions=continuous_actions,
            attack=attack,
            fusion=fusion,
            sensor_noise=sensor_noise,
            device=device,
            **scenario_kwargs,
        )
        self.metadata = {**SwarmParallelEnv.metadata, "name": f"swarmguard_{name}"}
        self.possible_agents = list(self._env.agent_names)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        dims = self._env.obs_dims
        self.observation_spaces = {
            a: spaces.Box(low=-np.inf, high=np.inf, shape=(dims[i],), dtype=np.float32) for i, a in enumerate(self.possible_agents)
        }
        if self.continuous_actions:
            e = self._env  # mpe: Box(0, 1, (5,)); multirotor: velocity setpoints Box(-v, v, (2,)) m/s
            self.action_spaces = {a: spaces.Box(low=e.action_low, high=e.action_high, shape=(e.action_dim,), dtype=np.float32)
                                  for a in self.possible_agents}
        else:
            self.action_spaces = {a: spaces.Discrete(5) for a in self.possible_agents}
        self.state_space = spaces.Box(low=-np.inf, high=np.inf, shape=(sum(dims),), dtype=np.float32)
        self._steps = 0
        self._last_obs: np.ndarray | None = None

    @property
    def vec_env(self):
        """The underlying batched env (B = 1)."""
        return self._env

    @functools.lru_cache(maxsize=None)  # noqa: B019 - same space object on every call (PettingZoo requires it)
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def _split(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        arr = obs[0].detach().to("cpu", torch.float32).numpy()
        self._last_obs = arr
        return {a: arr[i, : self._env.obs_dims[i]].copy() for i, a in enumerate(self.possible_agents)}

    def _infos(self, info: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
        """Per-agent infos; ``info`` None = at reset (no collisions yet, true_obs of the reset state)."""
        mal = self._env.malicious[0].tolist()
        coll = info["collisions"][0].tolist() if info is not None else [0] * len(self.possible_agents)
        attack = self._env.attack
        out = {
            a: {"malicious": bool(mal[i]), "attack": attack, "collisions": int(coll[i])} for i, a in enumerate(self.possible_agents)
        }
        if self._env.comm_active:
            src = info["true_obs"] if info is not None else self._env._last_true_obs
            true_obs = src[0].detach().to("cpu", torch.float32).numpy()
            for i, a in enumerate(self.possible_agents):
                out[a]["true_obs"] = true_obs[i, : self._env.obs_dims[i]].copy()
        return out

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs = self._env.reset(seed=seed)
        self.agents = self.possible_agents[:]
        self._steps = 0
        return self._split(obs), self._infos(None)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("all agents are done: call reset() before step()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action given for agent {missing[0]!r}")
        unknown = [a for a in actions if a not in self._index]
        if unknown:
            raise ValueError(f"action given for unknown agent {unknown[0]!r}")
        if self.continuous_actions:
            k = self._env.action_dim
            arr = np.zeros((1, len(self.possible_agents), k), dtype=np.float32)
            for a, act in actions.items():
                v = np.asarray(act, dtype=np.float32).reshape(-1)
                if v.shape != (k,):
                    raise ValueError(f"action for {a!r} must have {k} values, got shape {np.shape(act)}")
                arr[0, self._index[a]] = v
        else:
            arr = np.zeros((1, len(self.possible_agents)), dtype=np.int64)
            for a, act in actions.items():
                v = np.asarray(act)
                if v.size != 1 or not np.issubdtype(v.dtype, np.integer):
                    raise ValueError(f"action for {a!r} must be an int in [0, 5), got {act!r}")
                arr[0, self._index[a]] = int(v.reshape(()))
        obs, reward, _, info = self._env.step(torch.from_numpy(arr))
        self._steps += 1
        truncated = self._steps >= self.max_cycles
        rew = reward[0].tolist()
        agents = self.agents
        obs_d = self._split(obs)
        rewards = {a: float(rew[self._index[a]]) for a in agents}
        terminations = {a: False for a in agents}
        truncations = {a: truncated for a in agents}
        all_infos = self._infos(info)
        infos = {a: all_infos[a] for a in agents}
        obs_d = {a: obs_d[a] for a in agents}
        if truncated:
            self.agents = []
        return obs_d, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """All agents' observations concatenated (mpe2's ``state()``)."""
        if self._last_obs is None:
            raise RuntimeError("call reset() first")
        return np.concatenate([self._last_obs[i, :d] for i, d in enumerate(self._env.obs_dims)])

    def close(self) -> None:
        """Nothing to release."""


def parallel_env(name: str, **kwargs: Any) -> SwarmParallelEnv:
    """A PettingZoo ParallelEnv of scenario ``name`` (``"cooperative_navigation"``, ``"predator_prey"``).

    kwargs: ``n_agents``, ``max_cycles`` (25), ``continuous_actions``, ``attack``
    (:class:`sim.attacks.AttackConfig` or a mapping as in scenario files), ``fusion``,
    ``sensor_noise``, ``device``, ``landmarks`` (fixed positions), ``dynamics`` / ``multirotor``
    (multirotor continuous actions are ``Box(-max_speed_m_s, max_speed_m_s, (2,))`` m/s) and the
    scenario's own arguments (see ``sim.make_env``).
    """
    return SwarmParallelEnv(name, **kwargs)
