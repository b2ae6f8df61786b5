"""DDPG for a team of agents (independent learners, Lillicrap et al. [37]), discrete or continuous actions.

Each agent i has a deterministic actor ``pi_i(o_i) -> logits`` (relaxed to a
one-hot action with Gumbel-softmax, straight-through) and its own critic
``Q_i(o_i, a_i)`` that sees only its own observation and action.  All N actors
and all N critics are evaluated together (:class:`agents.networks.AgentMLP`).

Update, per minibatch of S transitions (shapes ``(S, N, ...)``)::

    y_i   = r_i + gamma (1 - terminal) Q'_i(o'_i, onehot(argmax pi'_i(o'_i)))

(``terminal`` is never set by a time limit: the 25-step episodes are bootstrapped
through their end, as in openai/maddpg.)
    L_Q   = mean_i (Q_i(o_i, a_i) - y_i)^2                  (eq. 3-4 of the paper)
    L_pi  = -mean_i Q_i(o_i, gumbel_softmax(pi_i(o_i))) + reg * mean(logits^2)
    theta' <- (1 - tau) theta' + tau theta                 (Polyak targets)

Continuous actions (``ActionSpace(kind="continuous", dim, high)``, e.g. the multirotor
velocity setpoints): the actor is ``a = high * tanh(pi_i(o_i))`` (the original DDPG),
exploration adds Gaussian noise ``N(0, (noise_std * high)^2)`` clipped to the bounds,
the critics see ``a / high``, the target uses ``tanh(pi'_i(o'_i))`` and the actor loss is
``-mean_i Q_i(o_i, tanh(pi_i(o_i))) + reg * mean(pre-tanh^2)``.

:mod:`agents.learners.maddpg` changes only what the critic sees (every agent's
observation and action); everything else is this file.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import Tensor

from agents.buffer import ReplayBuffer
from agents.learners.common import (
    Learner,
    check_positive,
    gumbel_softmax,
    guarded_steps,
    polyak,
    sample_actions,
    terminal_mask,
)
from agents.networks import AgentMLP


@dataclass(frozen=True)
class DDPGConfig:
    """Hyper-parameters of DDPG/MADDPG (defaults follow openai/maddpg where they fit a short budget)."""

    lr_actor: float = 1e-2
    """Adam learning rate of the actors."""
    lr_critic: float = 1e-2
    """Adam learning rate of the critics."""
    gamma: float = 0.95
    """Discount factor."""
    tau: float = 0.01
    """Polyak rate of the target networks."""
    batch_size: int = 256
    """Minibatch size S of each update."""
    buffer_size: int = 100_000
    """Replay capacity in transitions (one transition = one env step of one env)."""
    learning_starts: int = 2_500
    """Transitions collected before the first update."""
    update_every: int = 25
    """One gradient update per this many collected transitions (independent of the env batch B)."""
    hidden: int = 64
    """Units per hidden layer (the paper: 2 x 64, ReLU)."""
    n_layers: int = 2
    """Hidden layers per MLP."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip per optimiser step (0 = off)."""
    actor_reg: float = 1e-3
    """Weight of the squared-logit penalty on the actor (keeps logits bounded)."""
    gumbel_tau: float = 1.0
    """Temperature of the Gumbel-softmax relaxation in the actor loss (discrete actions)."""
    noise_std: float = 0.2
    """Continuous actions: std of the Gaussian exploration noise, as a fraction of the action bound."""

    def __post_init__(self) -> None:
        check_positive(self, "lr_actor", "lr_critic", "tau", "batch_size", "buffer_size", "update_every", "hidden", "gumbel_tau")
        check_positive(self, "learning_starts", "max_grad_norm", "actor_reg", "n_layers", "noise_std", allow_zero=True)
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"{type(self).__name__}.gamma must be in [0, 1], got {self.gamma}")
        if self.tau > 1.0:
            raise ValueError(f"{type(self).__name__}.tau must be in (0, 1], got {self.tau}")


class DDPG(Learner):
    """Independent DDPG learners for N agents (discrete or continuous actions)."""

    algo = "ddpg"
    supports_continuous = True
    centralized_critic = False
    Config = DDPGConfig

    def __init__(self, n_agents: int, obs_dim: int, cfg: DDPGConfig | None = None, **kw) -> None:
        super().__init__(n_agents, obs_dim, **kw)
        self.cfg = cfg = cfg or self.Config()
        g, dev, A, N = self.generator, self.device, self.n_actions, n_agents
        self.actor = AgentMLP(N, obs_dim, A, hidden=cfg.hidden, n_layers=cfg.n_layers, generator=g, device=dev)
        self.critic = AgentMLP(N, self.critic_in_dim(), 1, hidden=cfg.hidden, n_layers=cfg.n_layers, generator=g, device=dev)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic)
        self._actor_params, self._critic_params = list(self.actor.parameters()), list(self.critic.parameters())
        self.buffer = ReplayBuffer(cfg.buffer_size, N, obs_dim, device=dev, action_dim=A if self.continuous else None)
        self._since_update = 0
        self._eye = torch.eye(N, device=dev)

    # --- what the critic sees -------------------------------------------------
    def critic_in_dim(self) -> int:
        return self.obs_dim + self.n_actions

    def critic_input(self, obs: Tensor, own: Tensor, others: Tensor) -> tuple[Tensor, Tensor | None]:
        """Critic input: ``(per_agent (S, N, F), shared (S, Fs) | None)``; critic i scores ``own[:, i]``.

        obs ``(S, N, D)``; own/others ``(S, N, A)`` action vectors (``others``
        are the other agents' actions, unused by the independent critic).  The
        independent critic sees ``cat(o_i, a_i)`` and nothing shared.
        """
        return torch.cat([obs, own], dim=-1), None

    # --- acting -----------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Tensor, explore: bool = True) -> Tensor:
        """obs ``(B, N, D)`` -> actions ``(B, N)`` int64; exploring = sampling from the logits.
        Continuous: ``(B, N, A)`` = ``high * tanh(actor)``, plus clipped Gaussian noise when exploring."""
        out = self.actor(obs.to(self.device))
        if self.continuous:
            high = self.actions.high
            a = high * torch.tanh(out)
            if explore and self.cfg.noise_std > 0:
                noise = torch.randn(a.shape, generator=self.generator).to(a.device)
                a = (a + self.cfg.noise_std * high * noise).clamp(-high, high)
            return a
        return sample_actions(out, self.generator) if explore else out.argmax(-1)

    # --- learning ---------------------------------------------------------------
    def observe(self, obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, dones: Tensor,
                terminated: Tensor | None = None) -> dict[str, float]:
        """Store the B transitions of one vector step; run the updates they are due.

        The buffer keeps ``terminated`` (not ``dones``): ``next_obs`` is the true
        next observation even at a time-limit end, so the target bootstraps from it.
        """
        term = terminal_mask(terminated, dones)
        self._since_update += self.buffer.add(obs, actions, rewards, next_obs, term)
        if len(self.buffer) < max(self.cfg.learning_starts, 1):
            self._since_update = 0
            return {}
        logs: dict[str, float] = {}
        while self._since_update >= self.cfg.update_every:
            self._since_update -= self.cfg.update_every
            logs = self.update()
        return logs

    def update(self) -> dict[str, float]:
        """One gradient step on critics and actors (both losses from the current
        weights), then the Polyak step of the targets."""
        cfg, A = self.cfg, self.n_actions
        b = self.buffer.sample(cfg.batch_size, self.generator)
        if self.continuous:
            act = b.actions / self.actions.high  # (S, N, A) in [-1, 1]
        else:
            act = torch.nn.functional.one_hot(b.actions, A).float()  # (S, N, A)
        with torch.no_grad():
            if self.continuous:
                next_a = torch.tanh(self.target_actor(b.next_obs))
            else:
                next_a = torch.nn.functional.one_hot(self.target_actor(b.next_obs).argmax(-1), A).float()
            x, sh = self.critic_input(b.next_obs, next_a, next_a)
            q_next = self.target_critic(x, shared=sh).squeeze(-1)  # (S, N)
            y = b.rewards + cfg.gamma * (1.0 - b.dones).unsqueeze(-1) * q_next
        x, sh = self.critic_input(b.obs, act, act)
        proj = None if sh is None else self.critic.project_shared(sh)  # shared by both losses
        q = self.critic(x, shared_proj=proj).squeeze(-1)
        critic_loss = torch.mean((q - y) ** 2)

        logits = self.actor(b.obs)  # (S, N, A): logits, or pre-tanh actions when continuous
        if self.continuous:
            pi = torch.tanh(logits)
        else:
            pi = gumbel_softmax(logits, tau=cfg.gumbel_tau, hard=True, generator=self.generator)
        x_pi, _ = self.critic_input(b.obs, pi, act)
        self.critic.requires_grad_(False)  # the actor loss needs gradients w.r.t. actions only
        q_pi = self.critic(x_pi, shared_proj=None if proj is None else proj.detach()).squeeze(-1)
        self.critic.requires_grad_(True)
        actor_loss = -q_pi.mean() + cfg.actor_reg * (logits**2).mean()

        ok_c, ok_a = guarded_steps(
            [(self.critic_opt, critic_loss, self._critic_params), (self.actor_opt, actor_loss, self._actor_params)],
            cfg.max_grad_norm,
        )
        polyak(self.target_critic, self.critic, cfg.tau)
        polyak(self.target_actor, self.actor, cfg.tau)
        self.n_updates += 1
        self.skipped_updates += int(not ok_c) + int(not ok_a)
        return {"loss/critic": critic_loss.item(), "loss/actor": actor_loss.item(), "q/mean": q.detach().mean().item()}
