"""MADDPG (Lowe et al. [38]): decentralised actors, centralised critics.

Identical to :mod:`agents.learners.ddpg` except for what each critic sees:
critic i scores the *joint* observation and the *joint* action,
``Q_i(o_1..o_N, a_1..a_N)`` (eq. 2 of the paper).  In the actor loss only
agent i's action is replaced by its policy's relaxed sample; the others come
from the replay buffer.  All N critics share the same input layout, so the N
different joint-action vectors are built at once with a mask:

    joint[s, i, j] = own[s, j]    if i == j      (critic i, agent j)
                     others[s, j] otherwise

giving a ``(S, N, N*D + N*A)`` critic input and one batched forward pass.
"""

from __future__ import annotations

import torch
from torch import Tensor

from agents.learners.ddpg import DDPG, DDPGConfig

MADDPGConfig = DDPGConfig  # the same hyper-parameters


class MADDPG(DDPG):
    """N actors ``pi_i(o_i)`` and N centralised critics ``Q_i(o, a)``, evaluated together."""

    algo = "maddpg"
    centralized_critic = True

    def critic_in_dim(self) -> int:
        return self.n_agents * (self.obs_dim + self.n_actions)

    def critic_input(self, obs: Tensor, own: Tensor, others: Tensor) -> Tensor:
        """obs ``(S, N, D)``, own/others ``(S, N, A)`` -> ``(S, N, N*(D+A))``; row i is critic i's input."""
        s, n, _ = obs.shape
        eye = self._eye.view(1, n, n, 1)
        joint = others.unsqueeze(1) + eye * (own - others).unsqueeze(1)  # (S, N_critic, N_agent, A)
        all_obs = obs.reshape(s, 1, -1).expand(s, n, -1)
        return torch.cat([all_obs, joint.reshape(s, n, -1)], dim=-1)
