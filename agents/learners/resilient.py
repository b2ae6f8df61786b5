"""The Byzantine-resilient learner (Algorithm 1 of the paper).

Algorithm 1 is MADDPG-style actor-critic learning in which every agent's
observation is first rebuilt from its team-mates' reports by the *consensus*
(geometric median, line 15) and the *state update model* (own perception
weighted (1 + beta)/N, the consensus (N - beta - 1)/N, line 21).  Both run
inside the environment as its ``fusion`` (``agents.consensus`` implements the
``Fusion`` protocol; default defense ``geomed_su``), so the observations this
learner receives are already the fused ones and lines 16-19 are MADDPG's
update (:mod:`agents.learners.maddpg`).

Lines 10-13, the Byzantine estimate beta, come in two kinds (``defense_params["beta"]``):

- ``"flags"`` (the default): the number of reporters whose residuals to the geometric
  median the :class:`agents.consensus.ResidualScorer` currently flags
  (:class:`agents.consensus.FlagBetaEstimator`). The defense computes it itself every
  step; it needs the sensor noise (the run's ``sensor_noise``) and nothing else.
- ``"reward"``: the paper's estimate from rewards and penalties. After every step this
  learner feeds the team's rewards and penalties (``info["penalties"]``: collisions among
  team-mates) to a :class:`agents.consensus.PaperBetaEstimator`, which keeps
  ``rho = r_avg - pen_avg`` over the episode and maps it to ``beta = f(rho, N)``. ``f`` is
  measured, not guessed: :func:`agents.calibration.calibrate_reward_beta` runs the clean
  reference run's policy with 0 .. N/2 liars and records rho per step
  (``defense_params["calibration"]`` = that run's folder); the calibration is stored in
  the run folder (``beta_calibration.json``). A hand-set two-point map
  (``rho_clean``, ``rho_attacked``) is also accepted.

A number gives a fixed beta.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from torch import Tensor

from agents.learners.ddpg import DDPGConfig
from agents.learners.maddpg import MADDPG


@dataclass(frozen=True)
class ResilientConfig(DDPGConfig):
    """MADDPG's hyper-parameters plus the reward-based estimate's switch."""

    estimate_beta: bool = True
    """Feed a reward-based beta estimator every step (Alg. 1 lines 10-13); False keeps its beta at 0."""


class Resilient(MADDPG):
    """MADDPG over consensus-fused observations, with the paper's per-step beta estimate."""

    algo = "resilient"
    Config = ResilientConfig

    def __init__(self, n_agents: int, obs_dim: int, cfg: ResilientConfig | None = None, **kw) -> None:
        super().__init__(n_agents, obs_dim, cfg or ResilientConfig(), **kw)
        self.defense = None
        self.estimator = None

    def attach_defense(self, defense, estimator=None) -> None:
        """Connect the env's fusion and, for ``beta="reward"``, its ``PaperBetaEstimator``."""
        self.defense = defense
        self.estimator = estimator if self.cfg.estimate_beta else None

    def after_step(self, team_reward: Tensor, team_penalty: Tensor) -> None:
        """Lines 10-13: team_reward, team_penalty ``(B, T)`` of this step -> the reward estimator."""
        if self.estimator is not None:
            self.estimator.update(team_reward, team_penalty)


REWARD_BETA_KEYS = ("calibration", "calibration_episodes", "rho_clean", "rho_attacked", "integer")


def make_resilient_defense(cfg, params: dict, team_size: int, *, run: Path | None = None):
    """The resilient learner's defense with the paper's reward-based beta: ``(fusion, estimator)``.

    ``params`` (the run's completed ``defense_params``) has ``beta="reward"`` and either
    ``calibration`` (a finished clean run folder, or a ``beta_calibration.json``) with
    optional ``calibration_episodes``, or a hand-set ``rho_clean`` / ``rho_attacked``.
    The calibration is written to ``run/beta_calibration.json`` when ``run`` is given.
    """
    from agents.consensus import BetaCalibration, BetaConfig, PaperBetaEstimator, make_defense

    params = dict(params)
    params.pop("beta")
    kw = {k: params.pop(k) for k in REWARD_BETA_KEYS if k in params}
    if cfg.defense not in ("geomed_su", "mean_su"):
        raise ValueError(f"defense_params: beta='reward' needs a state-update defense (geomed_su, mean_su), not {cfg.defense!r}")
    if "calibration" in kw:
        if "rho_clean" in kw or "rho_attacked" in kw:
            raise ValueError("defense_params: give a calibration run or rho_clean/rho_attacked, not both")
        src = Path(str(kw["calibration"]))
        if src.is_file():
            cal = BetaCalibration.from_dict(json.loads(src.read_text()))
        else:
            from agents.calibration import calibrate_reward_beta

            cal = calibrate_reward_beta(src, cfg, episodes=int(kw.get("calibration_episodes", 128)))
        if "integer" in kw:
            cal = BetaCalibration(rho=cal.rho, rho_std=cal.rho_std, integer=bool(kw["integer"]), source=cal.source)
    elif "rho_clean" in kw and "rho_attacked" in kw:
        cal = BetaConfig(**{k: kw[k] for k in ("rho_clean", "rho_attacked", "integer") if k in kw})
    else:
        raise ValueError("defense_params: beta='reward' needs calibration=<clean run folder> "
                         "(or a hand-set rho_clean and rho_attacked)")
    est = PaperBetaEstimator(cfg.n_envs, team_size, cal, device=cfg.device, pool=True)
    if run is not None and isinstance(cal, BetaCalibration):
        Path(run).mkdir(parents=True, exist_ok=True)
        (Path(run) / "beta_calibration.json").write_text(json.dumps(cal.to_dict(), indent=1))
    try:
        return make_defense(cfg.defense, estimator=est, **params), est
    except ValueError as exc:
        raise ValueError(f"TrainConfig.defense_params: {exc}") from None
