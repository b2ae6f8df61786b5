"""MADDPG (Lowe et al. [38]): decentralised actors, centralised critics.

Identical to :mod:`agents.learners.ddpg` except for what each critic sees:
critic i scores the *joint* observation and the *joint* action,
``Q_i(o_1..o_N, a_1..a_N)`` (eq. 2 of the paper).  In the actor loss only
agent i's action is replaced by its policy's relaxed sample; the others come
from the replay buffer.  All N critics share the same input layout, so the N
different joint-action vectors are built at once with a mask:

    joint[s, i, j] = own[s, j]    if i == j      (critic i, agent j)
                     others[s, j] otherwise

giving a ``(S, N, N*A)`` per-critic input; the joint observation ``(S, N*D)``
is common to all critics and goes through their first layers as one GEMM.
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

    def critic_input(self, obs: Tensor, own: Tensor, others: Tensor) -> tuple[Tensor, Tensor]:
        """obs ``(S, N, D)``, own/others ``(S, N, A)`` -> ``(joint actions (S, N, N*A), joint obs (S, N*D))``.

        Row i of the joint actions is critic i's; the joint observation is the
        same for every critic and enters the first layer as one shared GEMM.
        """
        s, n, _ = obs.shape
        eye = self._eye.view(1, n, n, 1)
        joint = others.unsqueeze(1) + eye * (own - others).unsqueeze(1)  # (S, N_critic, N_agent, A)
        return joint.reshape(s, n, -1), obs.reshape(s, -1)
