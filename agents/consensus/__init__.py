"""Consensus defenses: exact batched geometric median, robust aggregators, the paper's
state update and beta estimate, residual (Lemma 1) reporter scoring, and Fusion-protocol
defenses built by :func:`make_defense`. See docs/consensus.md."""

from .aggregators import AGGREGATORS, aggregate, coord_median, krum, multikrum, trimmed_mean, wmsr
from .defenses import (
    DEFENSES,
    AggregatorDefense,
    GeoMedResidualExclusion,
    GeoMedStateUpdate,
    OwnOnly,
    StateUpdateConfig,
    StateUpdateDefense,
    WMSRDefense,
    make_defense,
)
from .detection import detection_rates
from .geomedian import GeoMedInfo, coordinate_median, geometric_median
from .resilience import (
    BetaCalibration,
    BetaConfig,
    FlagBetaEstimator,
    PaperBetaEstimator,
    ResidualConfig,
    ResidualScorer,
    c_alpha,
    calibrated_beta,
    clamp_beta,
    lemma1_threshold,
    noise_radius,
    paper_beta,
    state_update,
)

__all__ = [
    "AGGREGATORS",
    "DEFENSES",
    "AggregatorDefense",
    "BetaCalibration",
    "BetaConfig",
    "FlagBetaEstimator",
    "GeoMedInfo",
    "GeoMedResidualExclusion",
    "GeoMedStateUpdate",
    "OwnOnly",
    "PaperBetaEstimator",
    "ResidualConfig",
    "ResidualScorer",
    "StateUpdateConfig",
    "StateUpdateDefense",
    "WMSRDefense",
    "aggregate",
    "c_alpha",
    "calibrated_beta",
    "clamp_beta",
    "coord_median",
    "coordinate_median",
    "detection_rates",
    "geometric_median",
    "krum",
    "lemma1_threshold",
    "make_defense",
    "multikrum",
    "noise_radius",
    "paper_beta",
    "state_update",
    "trimmed_mean",
    "wmsr",
]
