"""Peer reports and their fusion (the ``Fusion`` protocol).

Every agent j perceives the absolute position of every entity (landmarks and
agents, optionally with Gaussian sensor noise) and broadcasts that *report* to
its team. Liars' reports are corrupted by :func:`sim.attacks.apply_attack`.
Each receiver then turns the R reports it got into its estimate of every
entity's position with a :class:`Fusion`; observations are built from those
estimates (relative positions = estimate - own true position).

The simulator's default (no defense) is :class:`MeanFusion`. Defenses live in
``agents/consensus`` and satisfy the same protocol; ``sim`` never imports them.

Partial sensing (:class:`SensingConfig`, beyond the paper): an agent perceives an entity
only within ``radius`` of itself and, independently, misses each (agent, entity) with
probability ``dropout`` per step; it always perceives itself. It reports only what it
perceives (a liar corrupts those reports; it claims no extra sightings), so the fusion
gets an entity-level mask ``(B, R, E)``: ``mask[b, r, e]`` = reporter r's report of entity
e exists = receiver r has its own view of e. Where a receiver has no own view, ``own``
holds its own true position (relative 0: "nothing known"), which is also what its
observation shows where no report of the entity exists at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

__all__ = ["Fusion", "MeanFusion", "SensingConfig", "perceive", "sensing_mask"]


@runtime_checkable
class Fusion(Protocol):
    """Turns a team's reports into each member's estimate of every entity."""

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None) -> Tensor:
        """own (B, R, E, d): each team member's own perception (honest);
        reports (B, R, E, d): what each member broadcast (liars' corrupted);
        mask (B, R) bool, True = that reporter's message arrived (None = all), or
        (B, R, E) bool under partial sensing: True = reporter r's report of entity e exists
        (= receiver r's own view of e; elsewhere ``own`` holds the receiver's position).
        Returns (B, R, E, d): each member's fused estimate of every entity."""
        ...


class MeanFusion:
    """No defense: every member takes the mean of all (arrived) reports.

    The result is the same for every receiver, so it is returned as an expanded
    view ``(B, R, E, d)`` of one ``(B, 1, E, d)`` mean (no copy). Envs where no
    report arrived fall back to each member's own perception.
    """

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is None:
            return reports.mean(dim=1, keepdim=True).expand_as(reports)
        if mask.dim() == 3:  # (B, R, E): per-entity reports (partial sensing)
            w = mask.to(reports.dtype)[..., None]  # (B, R, E, 1)
            n = w.sum(dim=1, keepdim=True)
            mean = (w * reports).sum(dim=1, keepdim=True) / n.clamp(min=1.0)
            return torch.where(n > 0, mean.expand_as(reports), own)
        w = mask.to(reports.dtype)[:, :, None, None]  # (B, R, 1, 1)
        n = w.sum(dim=1, keepdim=True)
        mean = (w * reports).sum(dim=1, keepdim=True) / n.clamp(min=1.0)
        return torch.where(n > 0, mean.expand_as(reports), own)

    def reset(self, env_mask: Tensor | None = None) -> None:
        """Stateless: nothing to clear."""


def perceive(
    true_pos: Tensor,
    n_reporters: int,
    noise_std: float,
    generator: torch.Generator | None,
) -> Tensor:
    """Each reporter's perception of every entity.

    Args:
        true_pos: ``(B, E, d)`` true absolute positions.
        n_reporters: R.
        noise_std: std of i.i.d. Gaussian noise per reporter, entity and coordinate (>= 0).
        generator: torch RNG for the noise.
    Returns:
        ``(B, R, E, d)``; with ``noise_std == 0`` an expanded view of ``true_pos`` (no copy).
    """
    B, E, d = true_pos.shape
    base = true_pos.unsqueeze(1).expand(B, n_reporters, E, d)
    if noise_std <= 0.0:
        return base
    noise = torch.randn((B, n_reporters, E, d), generator=generator, device=true_pos.device, dtype=true_pos.dtype)
    return base + noise_std * noise


@dataclass(frozen=True)
class SensingConfig:
    """Partial sensing (see module docstring). The default (no radius, no dropout) is full sensing."""

    radius: float | None = None
    """An agent perceives entities within this distance of itself (world units, > 0); None = everywhere."""
    dropout: float = 0.0
    """Probability in [0, 1) that an agent misses an entity at a step, independently per (agent, entity, step)."""

    def __post_init__(self) -> None:
        if self.radius is not None:
            if isinstance(self.radius, bool) or not isinstance(self.radius, (int, float)) or not math.isfinite(self.radius) \
                    or self.radius <= 0:
                raise ValueError(f"SensingConfig.radius must be a finite number > 0 or None, got {self.radius!r}")
        if isinstance(self.dropout, bool) or not isinstance(self.dropout, (int, float)) or not (0.0 <= self.dropout < 1.0):
            raise ValueError(f"SensingConfig.dropout must be a number in [0, 1), got {self.dropout!r}")

    @property
    def partial(self) -> bool:
        """Whether any agent can miss an entity."""
        return self.radius is not None or self.dropout > 0


def sensing_mask(
    observer_pos: Tensor,
    entity_pos: Tensor,
    cfg: SensingConfig,
    generator: torch.Generator | None,
    self_entity: Tensor,
) -> Tensor:
    """Which entities each observer perceives.

    Args:
        observer_pos: ``(B, R, d)`` the observers' true positions.
        entity_pos: ``(B, E, d)`` every entity's true position.
        cfg: the sensing limits.
        generator: torch RNG for the dropout draw (drawn only when ``cfg.dropout > 0``).
        self_entity: ``(R,)`` int64, observer r's own entity index (always perceived).
    Returns:
        ``(B, R, E)`` bool, True = observer r perceives entity e at this step.
    """
    B, R, _ = observer_pos.shape
    E = entity_pos.shape[1]
    seen = torch.ones(B, R, E, dtype=torch.bool, device=observer_pos.device)
    if cfg.radius is not None:
        dist = torch.linalg.vector_norm(entity_pos[:, None] - observer_pos[:, :, None], dim=-1)  # (B, R, E)
        seen &= dist <= cfg.radius
    if cfg.dropout > 0:
        seen &= torch.rand((B, R, E), generator=generator, device=observer_pos.device) >= cfg.dropout
    seen[:, torch.arange(R, device=seen.device), self_entity.to(seen.device)] = True
    return seen
