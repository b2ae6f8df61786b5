"""Transition storage, allocated once, batch dimension first.

- :class:`ReplayBuffer` — circular off-policy memory for DDPG/MADDPG/resilient:
  ``add`` takes a whole batch of B environments' transitions at once.
- :class:`RolloutBuffer` — on-policy storage ``(T, B, ...)`` for A2C.

Field shapes (C = capacity, N = agents, D = obs_dim):
``obs (C, N, D)`` float32, ``actions (C, N)`` int64 (or ``(C, N, A)`` float32 with
``action_dim=A``: continuous actions), ``rewards (C, N)``,
``next_obs (C, N, D)``, ``dones (C,)`` the *terminal* flags (1 = do not bootstrap
from ``next_obs``; a time-limit end is not terminal, see :mod:`agents.learners.common`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Batch:
    """A sampled minibatch; S = batch size."""

    obs: Tensor  # (S, N, D)
    actions: Tensor  # (S, N) int64, or (S, N, A) float32 (continuous)
    rewards: Tensor  # (S, N)
    next_obs: Tensor  # (S, N, D)
    dones: Tensor  # (S,) float 0/1, terminal (no bootstrap)


class ReplayBuffer:
    """Circular replay memory of ``capacity`` transitions of an N-agent team."""

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, *, device: str | torch.device = "cpu",
                 action_dim: int | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"ReplayBuffer: capacity must be >= 1, got {capacity}")
        if action_dim is not None and action_dim < 1:
            raise ValueError(f"ReplayBuffer: action_dim must be >= 1 or None, got {action_dim}")
        self.capacity, self.n_agents, self.obs_dim = capacity, n_agents, obs_dim
        self.action_dim = action_dim
        self.device = torch.device(device)
        kw = {"device": self.device}
        self.obs = torch.zeros(capacity, n_agents, obs_dim, **kw)
        self.next_obs = torch.zeros(capacity, n_agents, obs_dim, **kw)
        if action_dim is None:
            self.actions = torch.zeros(capacity, n_agents, dtype=torch.int64, **kw)
        else:
            self.actions = torch.zeros(capacity, n_agents, action_dim, dtype=torch.float32, **kw)
        self.rewards = torch.zeros(capacity, n_agents, **kw)
        self.dones = torch.zeros(capacity, **kw)
        self.pos = 0
        self.size = 0
        self.dropped = 0  # transitions refused because they held NaN/inf

    def __len__(self) -> int:
        return self.size

    def add(self, obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, dones: Tensor) -> int:
        """Store B transitions: obs/next_obs ``(B, N, D)``, actions/rewards ``(B, N)`` (continuous
        actions ``(B, N, A)``), dones ``(B,)``.

        Rows with a non-finite value are dropped and counted in ``dropped``.
        Returns the number stored.
        """
        b = obs.shape[0]
        expect = (b, self.n_agents, self.obs_dim)
        if tuple(obs.shape) != expect or tuple(next_obs.shape) != expect:
            raise ValueError(f"ReplayBuffer.add: obs/next_obs must be {expect}, got {tuple(obs.shape)}, {tuple(next_obs.shape)}")
        act_shape = (b, self.n_agents) if self.action_dim is None else (b, self.n_agents, self.action_dim)
        if tuple(actions.shape) != act_shape or tuple(rewards.shape) != (b, self.n_agents):
            raise ValueError(
                f"ReplayBuffer.add: actions must be {act_shape} and rewards {(b, self.n_agents)}, "
                f"got {tuple(actions.shape)}, {tuple(rewards.shape)}"
            )
        ok = (
            torch.isfinite(obs).flatten(1).all(1)
            & torch.isfinite(next_obs).flatten(1).all(1)
            & torch.isfinite(rewards).all(1)
        )
        if self.action_dim is not None:
            ok = ok & torch.isfinite(actions).flatten(1).all(1)
        if not bool(ok.all()):
            self.dropped += int((~ok).sum())
            obs, actions, rewards, next_obs, dones = obs[ok], actions[ok], rewards[ok], next_obs[ok], dones[ok]
            b = obs.shape[0]
        if b == 0:
            return 0
        if b > self.capacity:  # keep the newest
            obs, actions, rewards, next_obs, dones = (t[-self.capacity :] for t in (obs, actions, rewards, next_obs, dones))
            b = self.capacity
        idx = (self.pos + torch.arange(b, device=self.device)) % self.capacity
        self.obs[idx] = obs.to(self.device, torch.float32)
        self.next_obs[idx] = next_obs.to(self.device, torch.float32)
        self.actions[idx] = actions.to(self.device, self.actions.dtype)
        self.rewards[idx] = rewards.to(self.device, torch.float32)
        self.dones[idx] = dones.to(self.device, torch.float32)
        self.pos = (self.pos + b) % self.capacity
        self.size = min(self.size + b, self.capacity)
        return b

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """Uniformly sample ``batch_size`` transitions (with replacement)."""
        if self.size == 0:
            raise RuntimeError("ReplayBuffer.sample: the buffer is empty")
        idx = torch.randint(0, self.size, (batch_size,), generator=generator).to(self.device)
        return Batch(self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx])


class RolloutBuffer:
    """On-policy storage for T steps of B environments.

    ``obs``/``next_obs (T, B, N, D)``, ``actions (T, B, N)``, ``rewards (T, B, N)``,
    ``dones (T, B)`` (the episode ended at this step: the advantage chain is cut)
    and ``terminated (T, B)`` (it ended in a terminal state: no bootstrap).
    ``next_obs`` is kept per step so that a time-limit end inside a rollout is
    bootstrapped from the episode's real last observation, not the next reset's.
    """

    def __init__(self, n_steps: int, n_envs: int, n_agents: int, obs_dim: int, *, device: str | torch.device = "cpu") -> None:
        self.n_steps = n_steps
        kw = {"device": torch.device(device)}
        self.obs = torch.zeros(n_steps, n_envs, n_agents, obs_dim, **kw)
        self.next_obs = torch.zeros(n_steps, n_envs, n_agents, obs_dim, **kw)
        self.actions = torch.zeros(n_steps, n_envs, n_agents, dtype=torch.int64, **kw)
        self.rewards = torch.zeros(n_steps, n_envs, n_agents, **kw)
        self.dones = torch.zeros(n_steps, n_envs, **kw)
        self.terminated = torch.zeros(n_steps, n_envs, **kw)
        self.t = 0

    @property
    def last_obs(self) -> Tensor:
        """The observation after the latest step of this rollout ``(B, N, D)``."""
        if self.t == 0:
            raise RuntimeError("RolloutBuffer.last_obs: no step stored since the last clear()")
        return self.next_obs[self.t - 1]

    def full(self) -> bool:
        return self.t >= self.n_steps

    def add(self, obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, dones: Tensor,
            terminated: Tensor | None = None) -> None:
        """Store one step of all B envs (shapes as in :meth:`ReplayBuffer.add`; ``terminated``
        None = not terminal)."""
        if self.full():
            raise RuntimeError("RolloutBuffer.add: buffer full; call clear() after the update")
        self.obs[self.t] = obs
        self.next_obs[self.t] = next_obs
        self.actions[self.t] = actions
        self.rewards[self.t] = rewards
        self.dones[self.t] = dones.float()
        self.terminated[self.t] = 0.0 if terminated is None else terminated.float()
        self.t += 1

    def clear(self) -> None:
        self.t = 0
