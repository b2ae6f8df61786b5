"""swarmguard.sim: batched MPE-style multi-UAV scenarios, Byzantine attacks and the SITL vehicle simulator.

Public API:
    make_env(name, ...) -> VecEnv         batched torch environments (sim.env)
    parallel_env(name, **kwargs)          PettingZoo ParallelEnv (sim.pettingzoo_env; imported lazily)
    AttackConfig and the attack models    sim.attacks; apply_attack for any batch of reports
    Fusion, MeanFusion                    sim.comm
    integrate, contact_forces             sim.physics
"""

from __future__ import annotations

from typing import Any

from sim.attacks import (
    AttackConfig,
    BiasAttack,
    CollusionAttack,
    OnOffAttack,
    ReplacementAttack,
    SelfPositionLie,
    StealthyAttack,
    apply_attack,
)
from sim.comm import Fusion, MeanFusion
from sim.env import SCENARIO_NAMES, VecEnv, make_env
from sim.physics import contact_forces, integrate

__all__ = [
    "SCENARIO_NAMES",
    "AttackConfig",
    "BiasAttack",
    "CollusionAttack",
    "Fusion",
    "MeanFusion",
    "OnOffAttack",
    "ReplacementAttack",
    "SelfPositionLie",
    "StealthyAttack",
    "VecEnv",
    "apply_attack",
    "contact_forces",
    "integrate",
    "make_env",
    "parallel_env",
]


def __getattr__(name: str) -> Any:
    # PettingZoo/gymnasium are imported only when the adapter is asked for.
    if name == "parallel_env":
        from sim.pettingzoo_env import parallel_env

        return parallel_env
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
