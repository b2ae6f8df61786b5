"""Scenarios with mpe2's semantics: ``cooperative_navigation`` (simple_spread_v3), ``predator_prey`` (simple_tag_v3)."""

from __future__ import annotations

from sim.scenarios.base import DISCRETE_DIRECTIONS, MAX_AGENTS, MAX_LANDMARKS, Scenario
from sim.scenarios.cooperative_navigation import CooperativeNavigation, CooperativeNavigationConfig
from sim.scenarios.predator_prey import PredatorPrey, PredatorPreyConfig

SCENARIOS: dict[str, tuple[type[Scenario], type]] = {
    "cooperative_navigation": (CooperativeNavigation, CooperativeNavigationConfig),
    "predator_prey": (PredatorPrey, PredatorPreyConfig),
}
"""Scenario class and its config class, by name."""

__all__ = [
    "DISCRETE_DIRECTIONS",
    "MAX_AGENTS",
    "MAX_LANDMARKS",
    "SCENARIOS",
    "CooperativeNavigation",
    "CooperativeNavigationConfig",
    "PredatorPrey",
    "PredatorPreyConfig",
    "Scenario",
]
