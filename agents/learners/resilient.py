"""The Byzantine-resilient learner (Algorithm 1 of the paper).

Algorithm 1 is MADDPG-style actor-critic learning in which every agent's
observation is first rebuilt from its team-mates' reports by the *consensus*
(geometric median over the N - beta most trusted reporters, line 15) and the
*state update model* (own perception weighted (1 + beta)/N, the consensus of the
others (N - beta - 1)/N, line 21).  Both run inside the environment as its
``fusion`` (``agents.consensus`` implements the ``Fusion`` protocol), so the
observations this learner receives are already the fused ones.

What the learner adds to MADDPG is lines 10-13: after each episode it turns the
observed rewards and penalties (collisions) into the threat signal
``rho = r_avg - pen_avg`` and an estimate ``beta`` of the number of Byzantine
agents, and hands ``beta`` to the defense so the next episode's consensus and
state update use it.  The estimator is the consensus library's (see
``agents.consensus``); the learner only feeds it.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from agents.learners.ddpg import DDPGConfig
from agents.learners.maddpg import MADDPG


@dataclass(frozen=True)
class ResilientConfig(DDPGConfig):
    """MADDPG's hyper-parameters plus the Byzantine estimate's."""

    estimate_beta: bool = True
    """Update the defense's beta from each episode's rewards and penalties (Alg. 1 lines 10-13);
    False keeps the defense's configured beta fixed."""


class Resilient(MADDPG):
    """MADDPG over consensus-fused observations, with the per-episode beta estimate."""

    algo = "resilient"
    Config = ResilientConfig

    def __init__(self, n_agents: int, obs_dim: int, cfg: ResilientConfig | None = None, **kw) -> None:
        super().__init__(n_agents, obs_dim, cfg or ResilientConfig(), **kw)
        self.defense = None  # set by attach_defense
        self.beta_estimator = None

    def attach_defense(self, defense, beta_estimator=None) -> None:
        """Connect the env's fusion object and (optionally) an estimator
        ``estimator(episode_rewards (B, N), penalties (B, N)) -> beta`` whose
        output is written to the defense with ``defense.set_beta(beta)``."""
        self.defense = defense
        self.beta_estimator = beta_estimator

    def end_episode(self, episode_rewards: Tensor, info: dict) -> dict[str, float]:
        if not (self.cfg.estimate_beta and self.beta_estimator is not None and self.defense is not None):
            return {}
        penalties = info.get("episode_penalties")
        if penalties is None:
            penalties = episode_rewards.new_zeros(episode_rewards.shape)
        beta = self.beta_estimator(episode_rewards, penalties)
        self.defense.set_beta(beta)
        return {"consensus/beta": float(beta)}
