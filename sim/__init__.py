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

# Attribute -> module; everything is imported on first use (PEP 562), so that
# `import sim.sitl` or `swarmguard --help` does not pay for torch until needed.
_LAZY = {
    "AttackConfig": "sim.attacks",
    "BiasAttack": "sim.attacks",
    "CollusionAttack": "sim.attacks",
    "OnOffAttack": "sim.attacks",
    "ReplacementAttack": "sim.attacks",
    "SelfPositionLie": "sim.attacks",
    "StealthyAttack": "sim.attacks",
    "apply_attack": "sim.attacks",
    "Fusion": "sim.comm",
    "MeanFusion": "sim.comm",
    "SCENARIO_NAMES": "sim.env",
    "VecEnv": "sim.env",
    "make_env": "sim.env",
    "contact_forces": "sim.physics",
    "integrate": "sim.physics",
    "parallel_env": "sim.pettingzoo_env",
}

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
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
