"""Measure how well ``geomed_su_excl`` names liars, against the simulator's attack models.

:func:`detection_rates` runs a defense over ``steps`` synthetic steps: B envs, R
reporters, E entities (the first R are the reporters themselves) moving slowly in [-1, 1]^d, honest perception = truth +
N(0, sensor_noise), liars chosen per env by :func:`sim.attacks.sample_malicious`
and corrupted by :func:`sim.attacks.apply_attack` (the same code the envs use).
Per (env, reporter):

- ``tpr``: fraction of liars excluded (suspected) at the last step,
- ``fpr``: fraction of honest reporters excluded at the last step,
- ``fpr_any``: fraction of honest reporters excluded at *any* step,
- ``steps_to_detect``: mean first step at which a liar was excluded (detected ones only),
- ``err_mean`` / ``err_defense``: mean distance of the consensus to the truth with the
  plain mean and with the defense (last half of the run).
"""

from __future__ import annotations

import torch

__all__ = ["detection_rates"]


def detection_rates(
    attack,
    *,
    n_envs: int = 64,
    n_reporters: int = 9,
    n_entities: int = 18,
    d: int = 2,
    steps: int = 25,
    sensor_noise: float = 0.01,
    fraction: float = 0.3,
    generator: torch.Generator | None = None,
    defense=None,
    **defense_kw,
) -> dict:
    """Run ``defense`` (default ``make_defense("geomed_su_excl", sensor_noise=...)``) under
    ``attack`` (a ``sim.attacks`` model) and return the rates described in the module doc."""
    from sim.attacks import AttackConfig, apply_attack, sample_malicious

    from .defenses import make_defense

    g = generator if generator is not None else torch.Generator().manual_seed(0)
    B, R, E = n_envs, n_reporters, n_entities
    cfg = AttackConfig(model=attack, fraction=fraction)
    mal = sample_malicious(cfg, B, R, torch.arange(R), g)
    if defense is None:
        defense = make_defense("geomed_su_excl", sensor_noise=sensor_noise, **defense_kw)
    defense.reset()
    # entity r (< R) is reporter r itself (for SelfPositionLie), the rest are landmarks
    self_entity = torch.arange(R) if E >= R else None
    truth = torch.rand(B, 1, E, d, generator=g) * 2 - 1
    vel = 0.05 * torch.randn(B, 1, E, d, generator=g)
    ever = torch.zeros(B, R, dtype=torch.bool)
    first = torch.full((B, R), -1, dtype=torch.int64)
    err_mean = err_def = 0.0
    n_err = 0
    sus = torch.zeros(B, R, dtype=torch.bool)
    for t in range(steps):
        truth = (truth + vel).clamp(-1, 1)
        own = truth + sensor_noise * torch.randn(B, R, E, d, generator=g)
        rep = apply_attack(own, mal, cfg, g, t, self_entity=self_entity)
        out = defense(own, rep, None)
        sus = defense.suspects()
        newly = sus & (first < 0)
        first = torch.where(newly, torch.full_like(first, t), first)
        ever |= sus
        if t >= steps // 2:
            hon = (~mal)[:, :, None]
            err_def += float(((out - truth).norm(dim=-1) * hon).sum() / (hon.sum() * E))
            err_mean += float((rep.mean(1) - truth[:, 0]).norm(dim=-1).mean())
            n_err += 1
    n_l = int(mal.sum())
    n_h = int((~mal).sum())
    det = mal & (first >= 0)
    return {
        "attack": getattr(attack, "kind", type(attack).__name__),
        "liars": n_l,
        "honest": n_h,
        "tpr": float((sus & mal).sum()) / max(n_l, 1),
        "fpr": float((sus & ~mal).sum()) / max(n_h, 1),
        "fpr_any": float((ever & ~mal).sum()) / max(n_h, 1),
        "steps_to_detect": float(first[det].float().mean() + 1) if bool(det.any()) else float("nan"),
        "err_mean": err_mean / max(n_err, 1),
        "err_defense": err_def / max(n_err, 1),
    }
