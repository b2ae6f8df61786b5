"""Acting objects: a trained :class:`Policy` (what checkpoints load into) and a
:class:`RandomPolicy` baseline. Both map ``obs (B, N, obs_dim) -> actions (B, N)`` int64."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.learners.common import N_ACTIONS, sample_actions
from agents.networks import AgentMLP

NOOP = 0


class Policy:
    """N agents' actors evaluated together; greedy (argmax) unless a generator is given to ``act``.

    Rows of ``obs`` holding NaN/inf get the no-op action (hover) and are counted
    in ``nonfinite_rows`` rather than producing garbage actions.
    """

    def __init__(self, actor: AgentMLP, meta: dict[str, Any] | None = None) -> None:
        self.actor = actor
        self.meta = dict(meta or {})
        self.n_agents = actor.n_agents
        self.obs_dim = actor.in_dim
        self.n_actions = actor.out_dim
        self.device = next(actor.parameters()).device
        self.nonfinite_rows = 0

    def _obs(self, obs) -> Tensor:
        x = torch.as_tensor(np.asarray(obs) if not isinstance(obs, Tensor) else obs, dtype=torch.float32, device=self.device)
        if x.dim() == 2:
            x = x.unsqueeze(0)
        if x.dim() != 3 or x.shape[1] != self.n_agents or x.shape[2] > self.obs_dim:
            raise ValueError(f"Policy.act expects obs (B, {self.n_agents}, {self.obs_dim}), got {tuple(x.shape)}")
        if x.shape[2] < self.obs_dim:  # shorter observations are zero-padded, as the env does
            x = torch.nn.functional.pad(x, (0, self.obs_dim - x.shape[2]))
        return x

    @torch.no_grad()
    def logits(self, obs) -> Tensor:
        """obs ``(B, N, obs_dim)`` (tensor or array) -> action logits ``(B, N, n_actions)``."""
        return self.actor(torch.nan_to_num(self._obs(obs), nan=0.0, posinf=0.0, neginf=0.0))

    @torch.no_grad()
    def act(self, obs, generator: torch.Generator | None = None) -> Tensor:
        """obs ``(B, N, obs_dim)`` -> actions ``(B, N)`` int64 (``(N,)`` obs -> ``(1, N)``).

        Greedy by default; with ``generator`` a sample from the policy's logits.
        """
        x = self._obs(obs)
        bad = ~torch.isfinite(x).all(-1)  # (B, N)
        logits = self.actor(torch.where(bad.unsqueeze(-1), torch.zeros_like(x), x))
        a = sample_actions(logits, generator) if generator is not None else logits.argmax(-1)
        if bool(bad.any()):
            self.nonfinite_rows += int(bad.sum())
            a = torch.where(bad, torch.full_like(a, NOOP), a)
        return a

    __call__ = act


class RandomPolicy:
    """Uniformly random discrete actions from an explicit generator."""

    def __init__(self, n_agents: int, n_actions: int = N_ACTIONS, generator: torch.Generator | None = None) -> None:
        self.n_agents, self.n_actions = n_agents, n_actions
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)

    def act(self, obs) -> Tensor:
        b = obs.shape[0]
        return torch.randint(0, self.n_actions, (b, self.n_agents), generator=self.generator).to(
            obs.device if isinstance(obs, Tensor) else "cpu")

    __call__ = act


class HoverPolicy:
    """Every agent sends the no-op action throughout (moves only where contacts push it)."""

    def __init__(self, n_agents: int) -> None:
        self.n_agents = n_agents

    def act(self, obs) -> Tensor:
        return torch.zeros(obs.shape[0], self.n_agents, dtype=torch.int64)

    __call__ = act


SCRIPTED = ("nearest", "by_index", "hungarian")
"""Scripted cooperative-navigation references (:class:`ScriptedNavigation`)."""


class ScriptedNavigation:
    """Hand-written cooperative-navigation policies that act on the observation like a learner.

    Each agent picks a target landmark from its own observation (``[vel, pos, landmark_rel (2N),
    other_rel (2(N-1)), comm]``) and steers to it:

    - ``nearest``: the landmark nearest to it;
    - ``by_index``: landmark i for agent i (the designated reward's assignment);
    - ``hungarian``: its landmark under the assignment of agents to landmarks that minimises the
      summed distance (``scipy.optimize.linear_sum_assignment``), solved by each agent on its own
      estimates of every agent's and landmark's position.

    Steering: desired velocity ``gain * relative target`` (capped at ``max_speed``); the discrete
    action is the direction (of the 4) that best reduces the velocity error, or the no-op when the
    error is below ``deadband``. Because they read the observation, the scripts see exactly what a
    learner sees: under attack or partial sensing they are misled the same way. The defaults
    (gain 4, deadband 0.2) were the best of gains {1, 2, 4} x deadbands {0.05, 0.2} on 256
    episodes of seed 1 at N = 3, 5, 9 (the references are measured on other episodes).
    """

    def __init__(self, kind: str, n_agents: int, *, gain: float = 4.0, max_speed: float = 1.0,
                 deadband: float = 0.2) -> None:
        if kind not in SCRIPTED:
            raise ValueError(f"ScriptedNavigation: kind must be one of {list(SCRIPTED)}, got {kind!r}")
        self.kind, self.n_agents = kind, n_agents
        self.gain, self.max_speed, self.deadband = gain, max_speed, deadband
        self._dirs = torch.tensor([(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)])

    def targets(self, obs: Tensor) -> Tensor:
        """obs ``(B, N, 6N)`` -> each agent's target relative position ``(B, N, 2)``."""
        B, N = obs.shape[0], self.n_agents
        lm = obs[:, :, 4:4 + 2 * N].reshape(B, N, N, 2)  # (B, agent, landmark, 2) relative
        if self.kind == "by_index":
            return lm[:, torch.arange(N), torch.arange(N)]
        dist = torch.linalg.vector_norm(lm, dim=-1)  # (B, N, L)
        if self.kind == "nearest":
            return torch.gather(lm, 2, dist.argmin(-1)[:, :, None, None].expand(B, N, 1, 2)).squeeze(2)
        from scipy.optimize import linear_sum_assignment

        others = obs[:, :, 4 + 2 * N:4 + 2 * N + 2 * (N - 1)].reshape(B, N, N - 1, 2)
        out = torch.empty(B, N, 2)
        lm_np = lm.double().numpy()
        oth_np = others.double().numpy()
        for b in range(B):
            for i in range(N):
                agents = np.insert(oth_np[b, i], i, 0.0, axis=0)  # (N, 2): every agent relative to agent i
                cost = np.linalg.norm(agents[:, None, :] - lm_np[b, i][None, :, :], axis=-1)  # (agent, landmark)
                rows, cols = linear_sum_assignment(cost)
                out[b, i] = torch.from_numpy(lm_np[b, i, cols[rows == i][0]])
        return out

    @torch.no_grad()
    def act(self, obs) -> Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32).cpu()
        vel = x[:, :, 0:2]
        want = self.gain * self.targets(x)
        speed = torch.linalg.vector_norm(want, dim=-1, keepdim=True)
        want = want * (self.max_speed / speed.clamp_min(self.max_speed))
        err = want - vel
        a = (err @ self._dirs.T).argmax(-1) + 1  # (B, N) in 1..4
        still = torch.linalg.vector_norm(err, dim=-1) < self.deadband
        return torch.where(still, torch.zeros_like(a), a)

    __call__ = act


class ScriptedChase:
    """Predator-prey reference: every predator steers at the first prey's estimated position (from its
    observation, ``[vel, pos, obstacle_rel (2L), other_rel (2(N-1)), prey_vel]``); the prey hover.
    Steering as :class:`ScriptedNavigation`."""

    def __init__(self, n_predators: int, n_prey: int = 1, n_obstacles: int = 2, *, gain: float = 4.0,
                 max_speed: float = 1.0, deadband: float = 0.05) -> None:
        self.na, self.ng, self.nl = n_predators, n_prey, n_obstacles
        self.n_agents = n_predators + n_prey
        self.gain, self.max_speed, self.deadband = gain, max_speed, deadband
        self._dirs = torch.tensor([(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)])

    @torch.no_grad()
    def act(self, obs) -> Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32).cpu()[:, : self.na]
        prey = 4 + 2 * self.nl + 2 * (self.na - 1)  # the first prey in each predator's "others"
        want = self.gain * x[:, :, prey:prey + 2]
        speed = torch.linalg.vector_norm(want, dim=-1, keepdim=True)
        want = want * (self.max_speed / speed.clamp_min(self.max_speed))
        err = want - x[:, :, 0:2]
        a = (err @ self._dirs.T).argmax(-1) + 1
        a = torch.where(torch.linalg.vector_norm(err, dim=-1) < self.deadband, torch.zeros_like(a), a)
        return torch.cat([a, torch.zeros(a.shape[0], self.ng, dtype=torch.int64)], dim=1)

    __call__ = act
