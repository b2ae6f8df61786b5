"""A2C (Mnih et al. [36]) for a team of discrete-action agents, independent learners.

Each agent i has a stochastic policy ``pi_i(a | o_i)`` (categorical over the 5
actions) and a state-value critic ``V_i(o_i)``; all N of each are evaluated
together.  The B batched environments are rolled out for ``n_steps`` (default 5,
so five updates per 25-step episode), then one synchronous update::

    A_t   = GAE(lambda) of r + gamma V(o') - V(o)     (per agent, per env)
    L     = -mean(log pi(a|o) A) + vf_coef mean((V - R)^2) - ent_coef mean(H[pi])

Episodes end by time limit at ``max_cycles``: that end cuts the advantage chain
but is not terminal, so its return is bootstrapped from the value of the
episode's last observation (only ``terminated`` steps are not bootstrapped)::

    delta_t = r_t + gamma (1 - terminated_t) V(o'_t) - V(o_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1}
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from agents.buffer import RolloutBuffer
from agents.learners.common import Learner, check_positive, guarded_step, sample_actions, terminal_mask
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


def gae(rewards: Tensor, values: Tensor, next_values: Tensor, dones: Tensor, terminated: Tensor,
        gamma: float, lam: float) -> Tensor:
    """Generalised advantage estimates, ``(T, B, N)``.

    rewards/values/next_values ``(T, B, N)`` (``next_values[t] = V(o'_t)``, the value of
    the observation *after* step t, also at an episode end); dones/terminated ``(T, B)``
    float 0/1.  A done step cuts the chain; only a terminated one drops the bootstrap.
    """
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):  # loop over time only; everything else batched
        boot = (1.0 - terminated[t]).unsqueeze(-1)
        cont = (1.0 - dones[t]).unsqueeze(-1)
        delta = rewards[t] + gamma * boot * next_values[t] - values[t]
        last = delta + gamma * lam * cont * last
        adv[t] = last
    return adv


class A2C(Learner):
    """Synchronous advantage actor-critic over B envs, N agents."""

    algo = "a2c"
    supports_continuous = False
    Config = A2CConfig

    def __init__(self, n_agents: int, obs_dim: int, cfg: A2CConfig | None = None, **kw) -> None:
        super().__init__(n_agents, obs_dim, **kw)
        if self.continuous:
            raise ValueError("a2c supports discrete actions only (multirotor dynamics: actions='discrete', the setpoint directions)")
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

    def observe(self, obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, dones: Tensor,
                terminated: Tensor | None = None) -> dict[str, float]:
        if obs.shape[0] != self.n_envs:
            raise ValueError(f"A2C was built for n_envs={self.n_envs}, got a batch of {obs.shape[0]}")
        term = terminal_mask(terminated, dones)
        self.rollout.add(obs, actions, rewards, next_obs, dones.to(torch.bool) | term, term)  # terminal ends the episode too
        if not self.rollout.full():
            return {}
        logs = self.update()
        self.rollout.clear()
        return logs

    def update(self) -> dict[str, float]:
        cfg, ro = self.cfg, self.rollout
        values = self.critic(ro.obs).squeeze(-1)  # (T, B, N)
        with torch.no_grad():
            next_v = self.critic(ro.next_obs).squeeze(-1)  # (T, B, N): V(o'_t), one batched pass
            adv = gae(ro.rewards, values, next_v, ro.dones, ro.terminated, cfg.gamma, cfg.gae_lambda)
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
