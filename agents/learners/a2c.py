"""A2C (Mnih et al. [36]) for a team of discrete-action agents, independent learners.

Each agent i has a stochastic policy ``pi_i(a | o_i)`` (categorical over the 5
actions) and a state-value critic ``V_i(o_i)``; all N of each are evaluated
together.  The B batched environments are rolled out for ``n_steps`` (default 5,
so five updates per 25-step episode), then one synchronous update::

    A_t   = GAE(lambda) of r + gamma V(o') - V(o)     (per agent, per env)
    L     = -mean(log pi(a|o) A) + vf_coef mean((V - R)^2) - ent_coef mean(H[pi])

Episodes end by time limit at ``max_cycles``; the value after the last step is
bootstrapped unless the step was ``done``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from agents.buffer import RolloutBuffer
from agents.learners.common import Learner, check_positive, guarded_step, sample_actions
from agents.networks import AgentMLP


@dataclass(frozen=True)
class A2CConfig:
    """Hyper-parameters of A2C."""

    lr: float = 3e-3
    """Adam learning rate (actor and critic)."""
    gamma: float = 0.95
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda (1 = Monte-Carlo returns)."""
    n_steps: int = 5
    """Rollout length per update (bootstrapped from V at the cut; 25 = one whole mpe episode)."""
    ent_coef: float = 0.01
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Value-loss weight."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip (0 = off)."""
    normalize_advantages: bool = True
    """Standardise advantages per update."""
    hidden: int = 64
    """Units per hidden layer."""
    n_layers: int = 2
    """Hidden layers per MLP."""

    def __post_init__(self) -> None:
        check_positive(self, "lr", "n_steps", "hidden")
        check_positive(self, "ent_coef", "vf_coef", "max_grad_norm", "n_layers", allow_zero=True)
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"A2CConfig.{name} must be in [0, 1], got {getattr(self, name)}")


class A2C(Learner):
    """Synchronous advantage actor-critic over B envs, N agents."""

    algo = "a2c"
    Config = A2CConfig

    def __init__(self, n_agents: int, obs_dim: int, cfg: A2CConfig | None = None, **kw) -> None:
        super().__init__(n_agents, obs_dim, **kw)
        self.cfg = cfg = cfg or A2CConfig()
        g, dev = self.generator, self.device
        self.actor = AgentMLP(n_agents, obs_dim, self.n_actions, hidden=cfg.hidden, n_layers=cfg.n_layers,
                              generator=g, device=dev, out_scale=0.01)
        self.critic = AgentMLP(n_agents, obs_dim, 1, hidden=cfg.hidden, n_layers=cfg.n_layers, generator=g, device=dev)
        self.params = list(self.actor.parameters()) + list(self.critic.parameters())
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr)
        self.rollout = RolloutBuffer(cfg.n_steps, self.n_envs, n_agents, obs_dim, device=dev)

    @torch.no_grad()
    def act(self, obs: Tensor, explore: bool = True) -> Tensor:
        """obs ``(B, N, D)`` -> actions ``(B, N)``: a sample when exploring, else the mode."""
        logits = self.actor(obs.to(self.device))
        return sample_actions(logits, self.generator) if explore else logits.argmax(-1)

    def observe(self, obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, dones: Tensor) -> dict[str, float]:
        if obs.shape[0] != self.n_envs:
            raise ValueError(f"A2C was built for n_envs={self.n_envs}, got a batch of {obs.shape[0]}")
        self.rollout.add(obs, actions, rewards, next_obs, dones)
        if not self.rollout.full():
            return {}
        logs = self.update()
        self.rollout.clear()
        return logs

    def update(self) -> dict[str, float]:
        cfg, ro = self.cfg, self.rollout
        T = ro.n_steps
        values = self.critic(ro.obs).squeeze(-1)  # (T, B, N)
        with torch.no_grad():
            next_v = self.critic(ro.last_obs).squeeze(-1)  # (B, N)
            adv = torch.zeros_like(ro.rewards)
            last = torch.zeros_like(next_v)
            for t in reversed(range(T)):  # loop over time only; everything else batched
                nonterm = (1.0 - ro.dones[t]).unsqueeze(-1)
                v_next = next_v if t == T - 1 else values[t + 1]
                delta = ro.rewards[t] + cfg.gamma * nonterm * v_next - values[t]
                last = delta + cfg.gamma * cfg.gae_lambda * nonterm * last
                adv[t] = last
            returns = adv + values
            if cfg.normalize_advantages:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        logits = self.actor(ro.obs)  # (T, B, N, A)
        logp_all = torch.log_softmax(logits, -1)
        logp = logp_all.gather(-1, ro.actions.unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
        pg_loss = -(logp * adv).mean()
        v_loss = ((values - returns) ** 2).mean()
        loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
        ok = guarded_step(self.opt, loss, self.params, cfg.max_grad_norm)
        self.n_updates += 1
        self.skipped_updates += int(not ok)
        return {"loss/policy": pg_loss.item(), "loss/value": v_loss.item(), "loss/entropy": entropy.item()}
