"""Peer reports and their fusion (the ``Fusion`` protocol).

Every agent j perceives the absolute position of every entity (landmarks and
agents, optionally with Gaussian sensor noise) and broadcasts that *report* to
its team. Liars' reports are corrupted by :func:`sim.attacks.apply_attack`.
Each receiver then turns the R reports it got into its estimate of every
entity's position with a :class:`Fusion`; observations are built from those
estimates (relative positions = estimate - own true position).

The simulator's default (no defense) is :class:`MeanFusion`. Defenses live in
``agents/consensus`` and satisfy the same protocol; ``sim`` never imports them.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

__all__ = ["Fusion", "MeanFusion", "perceive"]


@runtime_checkable
class Fusion(Protocol):
    """Turns a team's reports into each member's estimate of every entity."""

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None) -> Tensor:
        """own (B, R, E, d): each team member's own perception (honest);
        reports (B, R, E, d): what each member broadcast (liars' corrupted);
        mask (B, R) bool, True = that reporter's message arrived (None = all).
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
