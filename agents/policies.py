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
