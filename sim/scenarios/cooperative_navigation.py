"""Cooperative navigation = mpe2 ``simple_spread_v3`` (full observability, no curriculum).

N agents (size 0.15, colliding, accel 5, no speed limit) must cover N landmarks
(size 0.05, not colliding); positions start uniform in ``[-1, 1]^2``.

- Reward of agent i: ``global * (1 - local_ratio) + local_i * local_ratio`` with
  ``global = -sum_landmarks min_agents dist`` and ``local_i = -#{j != i colliding with i}``
  (distance < 0.3).
- ``local_reward="designated"`` (not mpe2; an option for studying credit assignment): each
  agent i is also told off for its distance to *its* landmark i,
  ``local_i = -dist(agent i, landmark i) - #collisions_i`` ("navigate toward a designated
  landmark"). The observations are unchanged; the default ``"collisions"`` is mpe2's.
- Observation (6N): ``[self_vel(2), self_pos(2), landmark_rel(2N), other_rel(2(N-1)), comm(2(N-1)) = 0]``.
- Extras in ``info``: ``occupied_landmarks (B,)`` (landmarks with an agent within 0.1, mpe2's
  benchmark), ``min_dists (B,)`` (sum of the min agent distances), ``penalties (B, N)`` (the
  collisions again: the penalty of the paper's ``rho = r_avg - pen_avg``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from sim.physics import pairwise_delta
from sim.scenarios.base import MAX_AGENTS, Scenario

__all__ = ["CooperativeNavigation", "CooperativeNavigationConfig"]


@dataclass(frozen=True)
class CooperativeNavigationConfig:
    """Parameters of cooperative navigation (mpe2 ``simple_spread_v3`` arguments)."""

    n_agents: int = 3
    """N: number of agents and of landmarks (mpe2 ``N``), in [2, MAX_AGENTS = 1024]."""
    local_ratio: float = 0.5
    """Weight of the local (collision) reward; the global reward gets ``1 - local_ratio``. In [0, 1]."""
    local_reward: str = "collisions"
    """The local term: ``"collisions"`` (mpe2) or ``"designated"`` (collisions plus the distance of
    agent i to landmark i)."""

    LOCAL_REWARDS = ("collisions", "designated")

    def __post_init__(self) -> None:
        if not isinstance(self.n_agents, int) or isinstance(self.n_agents, bool) or self.n_agents < 2:
            raise ValueError(f"n_agents must be an int >= 2, got {self.n_agents!r}")
        if self.n_agents > MAX_AGENTS:
            raise ValueError(f"n_agents must be <= {MAX_AGENTS} (sim.scenarios.MAX_AGENTS), got {self.n_agents}")
        if not isinstance(self.local_ratio, (int, float)) or not math.isfinite(self.local_ratio) or not 0.0 <= self.local_ratio <= 1.0:
            raise ValueError(f"local_ratio must be in [0, 1], got {self.local_ratio!r}")
        if self.local_reward not in self.LOCAL_REWARDS:
            raise ValueError(f"local_reward must be one of {list(self.LOCAL_REWARDS)}, got {self.local_reward!r}")


class CooperativeNavigation(Scenario):
    """See module docstring."""

    name = "cooperative_navigation"
    mpe2_name = "simple_spread_v3"
    CAPTURE_RADIUS = 0.1

    def __init__(self, cfg: CooperativeNavigationConfig, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        self.cfg = cfg
        n = cfg.n_agents
        self.device = torch.device(device)
        self.n_agents = n
        self.n_landmarks = n
        self.agent_names = tuple(f"agent_{i}" for i in range(n))
        self.obs_dims = (6 * n,) * n
        kw = dict(device=self.device, dtype=dtype)
        self.agent_size = torch.full((n,), 0.15, **kw)
        self.agent_accel = torch.full((n,), 5.0, **kw)
        self.agent_max_speed = torch.full((n,), math.inf, **kw)
        self.has_max_speed = False
        self.landmark_size = torch.full((n,), 0.05, **kw)
        self.entity_size = torch.cat([self.agent_size, self.landmark_size])
        self.collide_index = torch.arange(n, device=self.device)  # agents only
        self.swarm = torch.ones(n, dtype=torch.bool, device=self.device)
        self.teams = (torch.arange(n, device=self.device),)
        self._not_eye = ~torch.eye(n, dtype=torch.bool, device=self.device)
        self._coll_dist = 0.3  # 0.15 + 0.15

    def sample_state(self, n_envs, generator, dtype):
        n = self.n_agents
        u = torch.rand(n_envs, 2 * n, 2, generator=generator, device=self.device, dtype=dtype) * 2.0 - 1.0
        return u[:, :n].contiguous(), u[:, n:].contiguous()

    def observation(self, agent_pos: Tensor, agent_vel: Tensor, landmark_pos: Tensor, est: Tensor | None = None) -> Tensor:
        n = self.n_agents
        rel_a, rel_l = self._relative(agent_pos, landmark_pos, est)  # complex (B, N, N), (B, N, L)
        B = rel_a.shape[0]
        lm = torch.view_as_real(rel_l).reshape(B, n, 2 * n)
        other = torch.view_as_real(self._off_diagonal(rel_a)).reshape(B, n, 2 * (n - 1))
        comm = agent_pos.new_zeros(B, n, 2 * (n - 1))
        return torch.cat([agent_vel, agent_pos, lm, other, comm], dim=-1)

    def reward(self, agent_pos: Tensor, landmark_pos: Tensor):
        d_la = pairwise_delta(landmark_pos, agent_pos)[1]  # (B, L, N)
        min_d = d_la.min(dim=2).values  # (B, L)
        min_dists = min_d.sum(dim=1)  # (B,)
        d_aa = self._agent_distances(agent_pos)
        collisions = ((d_aa < self._coll_dist) & self._not_eye).sum(dim=-1)  # (B, N)
        lr = self.cfg.local_ratio
        local = -collisions.to(agent_pos.dtype)
        if self.cfg.local_reward == "designated":
            local = local - torch.linalg.vector_norm(agent_pos - landmark_pos, dim=-1)  # agent i to landmark i
        reward = (-min_dists).unsqueeze(1) * (1.0 - lr) + local * lr
        extras = {
            "occupied_landmarks": (min_d < self.CAPTURE_RADIUS).sum(dim=1),
            "min_dists": min_dists,
            "penalties": collisions,
        }
        return reward, collisions, extras
