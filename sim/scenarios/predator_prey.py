"""Predator-prey = mpe2 ``simple_tag_v3`` (full observability, no curriculum, no shaping).

Agents are ordered as in mpe2: the ``num_adversaries`` predators first
(``adversary_0..``: size 0.075, accel 3, max_speed 1.0), then the
``num_good`` prey (``agent_0..``: size 0.05, accel 4, max_speed 1.3). Obstacles
(size 0.2, colliding, immovable) start uniform in ``[-0.9, 0.9]^2``, agents in
``[-1, 1]^2``.

- Prey reward: ``-10`` per predator touching it, minus a boundary penalty per axis
  ``bound(|x|)`` = 0 below 0.9, ``(|x| - 0.9) * 10`` below 1, else ``min(exp(2|x| - 2), 10)``.
- Predator reward: ``+10`` per (prey, predator) touching pair, shared by all predators.
- Observation: ``[self_vel, self_pos, obstacle_rel(2L), other_rel(2(N-1)), prey_vel]`` where
  ``prey_vel`` holds the velocities of the *other* prey: predators see ``2 * num_good`` values,
  prey ``2 * (num_good - 1)``; prey observations are zero-padded at the end to ``obs_dim``.
- Teams: predators exchange reports among themselves (the ``swarm`` the fusion defends),
  prey among themselves.
- Extras in ``info``: ``captures (B,)`` (touching (prey, predator) pairs), ``penalties (B, N)``
  (team-mates touching each agent: predator-predator and prey-prey contacts; a penalty, never a
  reward event, for the paper's ``rho = r_avg - pen_avg``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sim.scenarios.base import MAX_AGENTS, MAX_LANDMARKS, Scenario

__all__ = ["PredatorPrey", "PredatorPreyConfig"]


def _check_int(name: str, v: object, lo: int) -> None:
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")


@dataclass(frozen=True)
class PredatorPreyConfig:
    """Parameters of predator-prey (mpe2 ``simple_tag_v3`` arguments)."""

    num_good: int = 1
    """Number of prey (mpe2 ``num_good``), >= 1."""
    num_adversaries: int = 3
    """Number of predators (mpe2 ``num_adversaries``), >= 1."""
    num_obstacles: int = 2
    """Number of obstacles (mpe2 ``num_obstacles``), in [0, MAX_LANDMARKS = 1024]. Predators + prey <= MAX_AGENTS = 1024."""

    def __post_init__(self) -> None:
        _check_int("num_good", self.num_good, 1)
        _check_int("num_adversaries", self.num_adversaries, 1)
        _check_int("num_obstacles", self.num_obstacles, 0)
        if self.num_obstacles > MAX_LANDMARKS:
            raise ValueError(f"num_obstacles must be <= {MAX_LANDMARKS} (sim.scenarios.MAX_LANDMARKS), got {self.num_obstacles}")
        if self.num_good + self.num_adversaries > MAX_AGENTS:
            raise ValueError(
                f"num_adversaries + num_good = {self.num_adversaries} + {self.num_good} must be <= {MAX_AGENTS} "
                "(sim.scenarios.MAX_AGENTS)"
            )


def _bound(x: Tensor) -> Tensor:
    """mpe2's boundary penalty of ``|coordinate|`` x, elementwise."""
    return torch.where(
        x < 0.9,
        torch.zeros_like(x),
        torch.where(x < 1.0, (x - 0.9) * 10.0, torch.exp(2.0 * x - 2.0).clamp(max=10.0)),
    )


class PredatorPrey(Scenario):
    """See module docstring."""

    name = "predator_prey"
    mpe2_name = "simple_tag_v3"

    def __init__(self, cfg: PredatorPreyConfig, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        na, ng, nl = cfg.num_adversaries, cfg.num_good, cfg.num_obstacles
        n = na + ng
        self.n_agents = n
        self.n_landmarks = nl
        self.n_adversaries = na
        self.n_good = ng
        self.agent_names = tuple([f"adversary_{i}" for i in range(na)] + [f"agent_{i}" for i in range(ng)])
        base = 4 + 2 * nl + 2 * (n - 1)
        self.obs_dims = tuple([base + 2 * ng] * na + [base + 2 * (ng - 1)] * ng)
        kw = dict(device=self.device, dtype=dtype)
        adv = torch.arange(n, device=self.device) < na
        self.adversary = adv
        self.agent_size = torch.tensor([0.075] * na + [0.05] * ng, **kw)
        self.agent_accel = torch.tensor([3.0] * na + [4.0] * ng, **kw)
        self.agent_max_speed = torch.tensor([1.0] * na + [1.3] * ng, **kw)
        self.has_max_speed = True
        self.landmark_size = torch.full((nl,), 0.2, **kw)
        self.entity_size = torch.cat([self.agent_size, self.landmark_size])
        self.collide_index = torch.arange(n + nl, device=self.device)  # everything collides
        self.swarm = adv.clone()
        self.teams = (torch.arange(na, device=self.device), torch.arange(na, n, device=self.device))
        # velocity slots: other prey of each agent, padded with index n (a zero row)
        good = list(range(na, n))
        idx = [[g for g in good if g != i] for i in range(n)]
        idx = [row + [n] * (ng - len(row)) for row in idx]
        self._vel_index = torch.tensor(idx, dtype=torch.int64, device=self.device)  # (N, ng)
        self._coll_dist = self.agent_size[:, None] + self.agent_size[None, :]  # (N, N)
        # (i, j) pairs that count: adversary i with prey j
        self._adv_good = adv[:, None] & ~adv[None, :]
        # (i, j) team-mate pairs, i != j (contacts among predators or among prey)
        self._same_team = (adv[:, None] == adv[None, :]) & ~torch.eye(n, dtype=torch.bool, device=self.device)

    def sample_state(self, n_envs, generator, dtype):
        n, nl = self.n_agents, self.n_landmarks
        u = torch.rand(n_envs, n + nl, 2, generator=generator, device=self.device, dtype=dtype) * 2.0 - 1.0
        return u[:, :n].contiguous(), (u[:, n:] * 0.9).contiguous()

    def observation(self, agent_pos: Tensor, agent_vel: Tensor, landmark_pos: Tensor, est: Tensor | None = None) -> Tensor:
        n, nl, ng = self.n_agents, self.n_landmarks, self.n_good
        rel_a, rel_l = self._relative(agent_pos, landmark_pos, est)  # complex (B, N, N), (B, N, L)
        B = rel_a.shape[0]
        lm = torch.view_as_real(rel_l).reshape(B, n, 2 * nl)
        other = torch.view_as_real(self._off_diagonal(rel_a)).reshape(B, n, 2 * (n - 1))
        vel_ext = torch.cat([agent_vel, agent_vel.new_zeros(B, 1, 2)], dim=1)  # (B, N+1, 2)
        prey_vel = vel_ext[:, self._vel_index].reshape(B, n, 2 * ng)
        return torch.cat([agent_vel, agent_pos, lm, other, prey_vel], dim=-1)

    def reward(self, agent_pos: Tensor, landmark_pos: Tensor):
        d_aa = self._agent_distances(agent_pos)
        touch = (d_aa < self._coll_dist) & self._adv_good  # (B, N, N): adversary i touches prey j
        per_prey = touch.sum(dim=1)  # (B, N): predators touching each prey (0 for predators)
        per_adv = touch.sum(dim=2)  # (B, N): prey touched by each predator (0 for prey)
        captures = per_prey.sum(dim=1)  # (B,)
        dt = agent_pos.dtype
        bound = _bound(agent_pos.abs()).sum(dim=-1)  # (B, N)
        prey_rew = -10.0 * per_prey.to(dt) - bound
        adv_rew = (10.0 * captures.to(dt)).unsqueeze(1).expand_as(prey_rew)
        reward = torch.where(self.adversary, adv_rew, prey_rew)
        collisions = per_prey + per_adv
        penalties = ((d_aa < self._coll_dist) & self._same_team).sum(dim=-1)  # (B, N)
        return reward, collisions, {"captures": captures, "penalties": penalties}
