"""The Byzantine-resilient learner (Algorithm 1 of the paper).

Algorithm 1 is MADDPG-style actor-critic learning in which every agent's
observation is first rebuilt from its team-mates' reports by the *consensus*
(geometric median, line 15) and the *state update model* (own perception
weighted (1 + beta)/N, the consensus (N - beta - 1)/N, line 21).  Both run
inside the environment as its ``fusion`` (``agents.consensus`` implements the
``Fusion`` protocol; default defense ``geomed_su``), so the observations this
learner receives are already the fused ones and lines 16-19 are MADDPG's
update (:mod:`agents.learners.maddpg`).

What this learner adds is lines 10-13, the Byzantine estimate: after every
step it feeds the team's rewards and penalties (collisions) to the defense's
:class:`agents.consensus.PaperBetaEstimator`, which keeps
``rho = r_avg - pen_avg`` over the episode and maps it to ``beta = f(rho, N)``;
the defense reads that beta at the next step.  The map's two calibration
points (``rho_clean``, ``rho_attacked``) are the consensus library's
:class:`agents.consensus.BetaConfig` and can be set through the run's
``defense_params``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from agents.learners.ddpg import DDPGConfig
from agents.learners.maddpg import MADDPG


@dataclass(frozen=True)
class ResilientConfig(DDPGConfig):
    """MADDPG's hyper-parameters plus the Byzantine estimate's switch."""

    estimate_beta: bool = True
    """Feed the defense's beta estimator every step (Alg. 1 lines 10-13); False keeps its beta fixed."""


class Resilient(MADDPG):
    """MADDPG over consensus-fused observations, with the paper's per-step beta estimate."""

    algo = "resilient"
    Config = ResilientConfig

    def __init__(self, n_agents: int, obs_dim: int, cfg: ResilientConfig | None = None, **kw) -> None:
        super().__init__(n_agents, obs_dim, cfg or ResilientConfig(), **kw)
        self.defense = None
        self.estimator = None
        self._beta_sum = 0.0
        self._beta_n = 0

    def attach_defense(self, defense, estimator=None) -> None:
        """Connect the env's fusion and its ``PaperBetaEstimator`` (``update(reward, penalty)``, ``beta()``)."""
        self.defense = defense
        self.estimator = estimator if self.cfg.estimate_beta else None

    def after_step(self, team_reward: Tensor, team_penalty: Tensor) -> None:
        """Lines 10-13: team_reward, team_penalty ``(B, T)`` of this step -> the estimator."""
        if self.estimator is None:
            return
        self.estimator.update(team_reward, team_penalty)
        self._beta_sum += float(self.estimator.beta().float().mean())
        self._beta_n += 1

    def end_episode(self, episode_rewards: Tensor, info: dict) -> dict[str, float]:
        if self._beta_n == 0:
            return {}
        out = {"consensus/beta": self._beta_sum / self._beta_n}
        self._beta_sum, self._beta_n = 0.0, 0
        return out


def make_resilient_defense(name: str, params: dict, n_envs: int, team_size: int, device: str | torch.device = "cpu"):
    """The resilient learner's defense: ``(fusion, estimator | None)``.

    For ``geomed_su`` a :class:`PaperBetaEstimator` (calibrated by ``rho_clean`` /
    ``rho_attacked`` in ``params``) is attached; other defenses are built as named.
    """
    from agents.consensus import BetaConfig, PaperBetaEstimator, make_defense

    params = dict(params)
    beta_kw = {k: params.pop(k) for k in ("rho_clean", "rho_attacked", "integer") if k in params}
    if name != "geomed_su":
        if beta_kw:
            raise ValueError(f"defense_params {sorted(beta_kw)} apply only to the geomed_su defense, not {name!r}")
        return make_defense(name, **params), None
    est = PaperBetaEstimator(n_envs, team_size, BetaConfig(**beta_kw), device=device)
    return make_defense(name, estimator=est, **params), est
