"""The scenario interface: static entity properties, initial states, observations, rewards.

A scenario holds only constant tensors (sizes, accelerations, team masks) and
pure functions of the batched state; the state itself lives in
:class:`sim.env.VecEnv`. Entities are ordered as in mpe2's ``world.entities``:
the N agents first, then the L landmarks, so entity index ``i < N`` is agent i.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from sim.physics import pairwise_delta

__all__ = ["DISCRETE_DIRECTIONS", "MAX_AGENTS", "MAX_LANDMARKS", "Scenario", "others_index"]

MAX_AGENTS = 1024
"""Most agents a scenario accepts. The step holds ``(B, N, N)`` pairwise terms and, on the
comm path, ``(B, N, N + L, 2)`` reports: N = 1024 is ~16 MB per env in float32 already."""
MAX_LANDMARKS = 1024
"""Most landmarks (predator-prey: obstacles) a scenario accepts."""

DISCRETE_DIRECTIONS = ((0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0))
"""Unit force direction of mpe2's Discrete(5) actions: no-op, -x, +x, -y, +y."""


def others_index(n: int, device: torch.device | str = "cpu") -> Tensor:
    """``(n, n-1)`` int64: row i lists ``0..n-1`` without i, in order (mpe2's "others")."""
    full = torch.arange(n, device=device).expand(n, n)
    keep = ~torch.eye(n, dtype=torch.bool, device=device)
    return full[keep].reshape(n, n - 1)


class Scenario(ABC):
    """Static description and task logic of one scenario (see module docstring).

    Attributes (set by subclasses, all on ``device``):
        name: scenario name (``make_env``'s ``name``).
        mpe2_name: the equivalent mpe2 environment.
        n_agents: N. n_landmarks: L. dim_p: 2.
        agent_names: mpe2's agent names, length N.
        obs_dims: per-agent observation length (mpe2's); ``obs_dim = max(obs_dims)``.
        agent_size, agent_accel, agent_max_speed: ``(N,)`` (``inf`` = no limit).
        landmark_size: ``(L,)``.
        entity_size: ``(N + L,)``; collide_index: int64 indices of colliding entities.
        swarm: ``(N,)`` bool, the team the ``fusion`` defends and liars are drawn from under ``fraction``.
        teams: tuple of int64 agent-index tensors; reports are exchanged within a team.
    """

    name: str
    mpe2_name: str
    n_agents: int
    n_landmarks: int
    dim_p: int = 2
    agent_names: tuple[str, ...]
    obs_dims: tuple[int, ...]
    agent_size: Tensor
    agent_accel: Tensor
    agent_max_speed: Tensor
    landmark_size: Tensor
    entity_size: Tensor
    collide_index: Tensor
    swarm: Tensor
    teams: tuple[Tensor, ...]

    @property
    def obs_dim(self) -> int:
        return max(self.obs_dims)

    @property
    def n_entities(self) -> int:
        return self.n_agents + self.n_landmarks

    @abstractmethod
    def sample_state(self, n_envs: int, generator: torch.Generator | None, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Initial ``agent_pos (B, N, 2)`` and ``landmark_pos (B, L, 2)`` (velocities start at 0)."""

    @abstractmethod
    def observation(self, agent_pos: Tensor, agent_vel: Tensor, landmark_pos: Tensor, est: Tensor | None = None) -> Tensor:
        """``(B, N, obs_dim)`` observations, zero-padded past each agent's ``obs_dims[i]``.

        Args:
            agent_pos, agent_vel: ``(B, N, 2)`` true own state.
            landmark_pos: ``(B, L, 2)`` true landmark positions.
            est: ``(B, N, N + L, 2)``: receiver i's estimate of every entity's absolute position
                (agents first); None = the true positions.
        """

    @abstractmethod
    def reward(self, agent_pos: Tensor, landmark_pos: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """``reward (B, N)``, ``collisions (B, N)`` and scenario extras for ``info``, from the new state."""

    def _agent_distances(self, agent_pos: Tensor) -> Tensor:
        """``(B, N, N)`` pairwise agent distances."""
        return pairwise_delta(agent_pos, agent_pos)[1]

    @staticmethod
    def _relative(agent_pos: Tensor, landmark_pos: Tensor, est: Tensor | None) -> tuple[Tensor, Tensor]:
        """Complex ``(B, N, N)`` agent and ``(B, N, L)`` landmark positions relative to each receiver.

        ``[b, i, e] = estimate_i(e) - own_pos_i``. Complex numbers keep the broadcast
        contiguous, which is ~10x faster on CPU than a trailing dimension of 2.
        """
        n = agent_pos.shape[1]
        pc = torch.view_as_complex(agent_pos.contiguous())  # (B, N)
        if est is None:
            lc = torch.view_as_complex(landmark_pos.contiguous())
            return pc.unsqueeze(1) - pc.unsqueeze(2), lc.unsqueeze(1) - pc.unsqueeze(2)
        try:
            ec = torch.view_as_complex(est)
        except RuntimeError:
            ec = torch.view_as_complex(est.contiguous())
        rel = ec - pc.unsqueeze(-1)  # (B, N, E)
        return rel[:, :, :n], rel[:, :, n:]

    @staticmethod
    def _off_diagonal(x: Tensor) -> Tensor:
        """``(B, N, N) -> (B, N, N-1)``: row i without its element i, order kept (mpe2's "others")."""
        B, n, _ = x.shape
        return x.reshape(B, n * n)[:, 1:].reshape(B, n - 1, n + 1)[:, :, :n].reshape(B, n, n - 1)
