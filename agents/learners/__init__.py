"""The learners: A2C, DDPG, MADDPG and the Byzantine-resilient learner (Algorithm 1).

``make_learner(algo, n_agents, obs_dim, params, ...)`` builds one by name;
``ALGOS`` lists the names and ``config_class(algo)`` the typed config of each.
"""

from __future__ import annotations

from typing import Any

import torch

from agents.learners.a2c import A2C, A2CConfig
from agents.learners.common import DISCRETE5, ActionSpace, Learner, config_from_dict
from agents.learners.ddpg import DDPG, DDPGConfig
from agents.learners.maddpg import MADDPG
from agents.learners.resilient import Resilient, ResilientConfig

LEARNERS: dict[str, type[Learner]] = {"a2c": A2C, "ddpg": DDPG, "maddpg": MADDPG, "resilient": Resilient}
ALGOS = tuple(LEARNERS)


def config_class(algo: str) -> type:
    return _cls(algo).Config


def _cls(algo: str) -> type[Learner]:
    try:
        return LEARNERS[algo]
    except KeyError:
        raise ValueError(f"unknown algo {algo!r}; choose one of {list(ALGOS)}") from None


def make_learner(
    algo: str,
    n_agents: int,
    obs_dim: int,
    params: dict[str, Any] | None = None,
    *,
    n_envs: int = 1,
    generator: torch.Generator | None = None,
    device: str | torch.device = "cpu",
    actions: ActionSpace | None = None,
) -> Learner:
    """Build learner ``algo`` with hyper-parameter overrides ``params`` (unknown keys are errors).

    ``actions``: the :class:`ActionSpace` (default mpe2's 5 discrete actions); continuous
    actions work with ddpg, maddpg and resilient, not a2c."""
    cls = _cls(algo)
    cfg = config_from_dict(cls.Config, params, what=f"{algo} params")
    return cls(n_agents, obs_dim, cfg, n_envs=n_envs, generator=generator, device=device, actions=actions)


def supports_continuous(algo: str) -> bool:
    """Whether learner ``algo`` can act with continuous actions (the DDPG family)."""
    return _cls(algo).supports_continuous


__all__ = ["A2C", "A2CConfig", "ALGOS", "DDPG", "DDPGConfig", "DISCRETE5", "ActionSpace", "Learner", "MADDPG", "Resilient",
           "ResilientConfig", "config_class", "make_learner", "supports_continuous"]
