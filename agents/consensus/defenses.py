"""Defenses that satisfy ``sim.comm.Fusion`` (see docs/ARCHITECTURE.md), and ``make_defense``.

Every defense is called as ``fusion(own, reports, mask)``:

- ``own (B, R, E, d)``: each team member's own (honest) perception,
- ``reports (B, R, E, d)``: what each member broadcast (liars' corrupted),
- ``mask (B, R)`` bool or None: True = that reporter's message arrived,

and returns ``(B, R, E, d)``: each member's fused estimate of every entity.
Reports that are NaN/inf are dropped (treated as not arrived for that entity) and
counted in ``defense.n_dropped``.  Where no report of an entity is usable, a member
falls back to its own perception.  ``reset(env_mask (B,) | None)`` clears per-episode
state (only the stateful defenses have any).

Names for :func:`make_defense`:

================  ====================================================================
mean              mean of the arrived reports (the simulator's no-defense baseline)
geomed            geometric median of the arrived reports
geomed_su         geometric median + the paper's state update (Algorithm 1 line 21)
geomed_su_excl    + residual scoring (Lemma 1 threshold, CUSUM over entities and time)
                  and exclusion of suspects from the median (lines 14-15)
coord_median      coordinate-wise median
trimmed_mean      coordinate-wise trimmed mean (``f`` per side)
krum, multikrum   Krum / multi-Krum (``f``, ``m``)
wmsr              W-MSR: each member trims up to ``f`` values above / below its own
================  ====================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from . import aggregators as agg
from .geomedian import geometric_median
from .resilience import (
    BetaConfig,
    PaperBetaEstimator,
    ResidualConfig,
    ResidualScorer,
    check_config_kwargs,
    clamp_beta,
    state_update,
)

__all__ = [
    "DEFENSES",
    "make_defense",
    "AggregatorDefense",
    "GeoMedStateUpdate",
    "GeoMedResidualExclusion",
    "WMSRDefense",
]


def _check_inputs(own: Tensor, reports: Tensor, mask: Tensor | None, where: str) -> tuple[Tensor, Tensor]:
    """Validate and return ``(valid (B, R, E) bool, clean reports (B, R, E, d))``."""
    if not isinstance(reports, Tensor) or reports.ndim != 4 or not reports.is_floating_point():
        raise ValueError(f"{where}: reports must be a float (B, R, E, d) tensor, got {getattr(reports, 'shape', type(reports))}")
    if not isinstance(own, Tensor) or own.shape != reports.shape:
        raise ValueError(f"{where}: own must have reports' shape {tuple(reports.shape)}, got {getattr(own, 'shape', None)}")
    B, R, E = reports.shape[:3]
    if mask is not None and (not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.shape != (B, R)):
        raise ValueError(f"{where}: mask must be a bool (B, R)={(B, R)} tensor or None, got {getattr(mask, 'dtype', type(mask))} {tuple(getattr(mask, 'shape', ()))}")
    if bool(torch.isfinite(reports.sum())):  # fast path: one reduction (huge values take the slow path)
        if mask is None:
            return torch.ones((), dtype=torch.bool, device=reports.device).expand(B, R, E), reports
        return mask[:, :, None].expand(B, R, E), reports
    finite = torch.isfinite(reports).all(-1)  # (B, R, E)
    valid = finite if mask is None else finite & mask[:, :, None]
    if not bool(finite.all()):
        reports = torch.where(finite[..., None], reports, torch.zeros((), dtype=reports.dtype, device=reports.device))
    return valid, reports


class _Base:
    name = "base"

    def __init__(self) -> None:
        self.n_dropped = 0
        """Reports (reporter, entity) dropped because they were NaN/inf."""

    def _prep(self, own, reports, mask):
        valid, clean = _check_inputs(own, reports, mask, type(self).__name__)
        nd = int((~torch.isfinite(reports).all(-1)).sum()) if clean is not reports else 0
        self.n_dropped += nd
        return valid, clean

    def reset(self, env_mask: Tensor | None = None) -> None:
        """Stateless: nothing to clear."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


def _consensus(fn, reports: Tensor, valid: Tensor, **kw) -> tuple[Tensor, Tensor]:
    """Run aggregator ``fn`` over reporters: reports (B, R, E, d), valid (B, R, E)
    -> (consensus (B, E, d), usable (B, E) bool)."""
    pts = reports.transpose(1, 2)  # (B, E, R, d)
    v = valid.transpose(1, 2)  # (B, E, R)
    usable = v.any(-1)
    if bool(v.all()):
        return fn(pts, mask=None, **kw), usable
    if not bool(usable.all()):
        v = v | ~usable[..., None]  # any value; replaced by own below
    return fn(pts, mask=v, **kw), usable


def _broadcast(cons: Tensor, usable: Tensor, own: Tensor) -> Tensor:
    """(B, E, d) consensus -> (B, R, E, d), own perception where nothing was usable."""
    out = cons[:, None].expand_as(own)
    if bool(usable.all()):
        return out
    return torch.where(usable[:, None, :, None], out, own)


_AGG_OPTIONS = {
    "mean": (),
    "geomed": ("tol", "max_iter"),
    "coord_median": (),
    "trimmed_mean": ("f",),
    "krum": ("f",),
    "multikrum": ("f", "m"),
}


class AggregatorDefense(_Base):
    """Every member takes the same robust aggregate of the arrived reports.

    ``AggregatorDefense("krum", f=2)``; options per aggregator: mean/coord_median: none;
    geomed: tol, max_iter; trimmed_mean, krum: f; multikrum: f, m.
    """

    def __init__(self, aggregator: str, **options) -> None:
        super().__init__()
        if aggregator not in _AGG_OPTIONS:
            raise ValueError(f"AggregatorDefense: unknown aggregator {aggregator!r}; choose one of {sorted(_AGG_OPTIONS)}")
        bad = sorted(set(options) - set(_AGG_OPTIONS[aggregator]))
        if bad:
            raise ValueError(f"{aggregator}: unknown option(s) {bad}; valid: {list(_AGG_OPTIONS[aggregator])}")
        self.name = aggregator
        self.options = dict(options)
        self._fn = agg.AGGREGATORS[aggregator]

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        valid, clean = self._prep(own, reports, mask)
        if self.name == "mean" and bool(valid.all()):
            return clean.mean(1, keepdim=True).expand_as(own)
        cons, usable = _consensus(self._fn, clean, valid, **self.options)
        return _broadcast(cons, usable, own)


@dataclass(frozen=True)
class StateUpdateConfig:
    """Options of ``geomed_su``."""

    beta: float = 0.0
    """Fixed estimate of the number of Byzantine agents (clamped to [0, min(N/2, N-1)]);
    replaced per env by ``set_beta`` or by a ``PaperBetaEstimator`` passed as ``estimator``."""

    def __post_init__(self) -> None:
        if isinstance(self.beta, bool) or not isinstance(self.beta, (int, float)) or not (self.beta >= 0) or self.beta == float("inf"):
            raise ValueError(f"StateUpdateConfig.beta must be a finite number >= 0, got {self.beta!r}")


class GeoMedStateUpdate(_Base):
    """Geometric-median consensus + the paper's state update (Algorithm 1 line 21)::

        s_hat_i = (1+beta)/N * own_i + (N-beta-1)/N * geomed(arrived reports)

    N is the number of reports of that entity that arrived. beta comes from, in
    order: ``estimator.beta()`` when a :class:`PaperBetaEstimator` is attached, the
    last ``set_beta(...)``, else ``beta``. The paper's line 14 drops beta agents from
    the median but names no rule for which; this defense keeps them all (see
    ``geomed_su_excl`` for a rule).
    """

    name = "geomed_su"

    def __init__(self, beta: float = 0.0, estimator: PaperBetaEstimator | None = None, **geomed_options) -> None:
        super().__init__()
        self.cfg = StateUpdateConfig(beta=beta)
        bad = sorted(set(geomed_options) - {"tol", "max_iter"})
        if bad:
            raise ValueError(f"geomed_su: unknown option(s) {bad}; valid: ['beta', 'estimator', 'tol', 'max_iter']")
        if estimator is not None and not isinstance(estimator, PaperBetaEstimator):
            raise ValueError(f"geomed_su: estimator must be a PaperBetaEstimator, got {type(estimator).__name__}")
        self.estimator = estimator
        self.geomed_options = geomed_options
        self._beta: Tensor | float = float(beta)

    def set_beta(self, beta) -> None:
        """beta: float or ``(B,)`` tensor (used until the next ``set_beta``)."""
        t = torch.as_tensor(beta)
        if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
            raise ValueError(f"set_beta: beta must be finite and >= 0, got {beta!r}")
        self._beta = t if t.ndim else float(t)

    def current_beta(self):
        return self.estimator.beta() if self.estimator is not None else self._beta

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        valid, clean = self._prep(own, reports, mask)
        cons, usable = _consensus(geometric_median, clean, valid, **self.geomed_options)
        n = valid.sum(1).to(own.dtype)[:, None, :, None]  # (B, 1, E, 1)
        beta = self.current_beta()
        if isinstance(beta, Tensor):
            beta = beta.to(device=own.device, dtype=own.dtype).reshape(-1, 1, 1, 1)
        out = state_update(own, cons[:, None], beta, n)
        return torch.where(usable[:, None, :, None], out, own)

    def reset(self, env_mask: Tensor | None = None) -> None:
        if self.estimator is not None:
            self.estimator.reset(env_mask)


class GeoMedResidualExclusion(_Base):
    """Geometric median + residual scoring and exclusion (+ state update).

    Each step: (1) median over arrived reports of reporters not currently excluded;
    (2) every arrived report is flagged per entity when its distance to that median
    exceeds the Lemma-1 threshold ``(1 + C_alpha) * r``; (3) flags feed a per-env,
    per-reporter CUSUM (:class:`ResidualScorer`); reporters above the alarm are
    excluded (fewer than half), and where the excluded set changed the median is
    recomputed without them; (4) optionally the paper's state update with
    ``beta = max(beta, number excluded)``.

    ``suspects() -> (B, R)`` names the currently excluded reporters; ``scorer`` holds
    the CUSUM and the cumulative flag counts; ``last_flags (B, R, E)``.
    """

    name = "geomed_su_excl"

    def __init__(self, *, state_update: bool = True, beta: float = 0.0, tol=None, max_iter: int = 200, **residual) -> None:
        super().__init__()
        check_config_kwargs(ResidualConfig, residual, "geomed_su_excl")
        self.cfg = ResidualConfig(**residual)
        StateUpdateConfig(beta=beta)
        if not isinstance(state_update, bool):
            raise ValueError(f"geomed_su_excl: state_update must be a bool, got {state_update!r}")
        self.use_state_update = state_update
        self.beta = float(beta)
        self.geomed_options = {"tol": tol, "max_iter": max_iter}
        self.scorer = ResidualScorer(self.cfg)
        self.excluded: Tensor | None = None
        self.last_flags: Tensor | None = None

    def suspects(self) -> Tensor:
        """``(B, R)`` bool, reporters excluded from the consensus at the last step."""
        if self.excluded is None:
            raise RuntimeError("geomed_su_excl.suspects: no step taken yet")
        return self.excluded.clone()

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        valid, clean = self._prep(own, reports, mask)
        B, R, E, d = clean.shape
        if self.excluded is None or self.excluded.shape != (B, R) or self.excluded.device != clean.device:
            self.excluded = torch.zeros(B, R, dtype=torch.bool, device=clean.device)
        prev = self.excluded
        trusted = valid & ~prev[:, :, None]
        cons, usable = _consensus(geometric_median, clean, trusted, **self.geomed_options)
        self.last_flags = self.scorer.update(clean, cons, valid & usable[:, None, :])
        arrived = valid.any(-1)
        new = self.scorer.exclusion(arrived)
        changed = (new != prev).any(-1)  # (B,)
        if bool(changed.any()):
            idx = torch.nonzero(changed).squeeze(-1)
            tr = valid[idx] & ~new[idx][:, :, None]
            c2, u2 = _consensus(geometric_median, clean[idx], tr, **self.geomed_options)
            cons = cons.index_copy(0, idx, c2)
            usable = usable.index_copy(0, idx, u2)
        self.excluded = new
        if not self.use_state_update:
            return _broadcast(cons, usable, own)
        n = valid.sum(1).to(own.dtype)[:, None, :, None]
        beta = torch.clamp(new.sum(-1).to(own.dtype), min=self.beta).reshape(B, 1, 1, 1)
        out = state_update(own, cons[:, None], clamp_beta(beta, n), n)
        return torch.where(usable[:, None, :, None], out, own)

    def reset(self, env_mask: Tensor | None = None) -> None:
        self.scorer.reset(env_mask)
        if self.excluded is not None:
            if env_mask is None:
                self.excluded.zero_()
            else:
                self.excluded.masked_fill_(env_mask.to(self.excluded.device)[:, None], False)


class WMSRDefense(_Base):
    """W-MSR: member i, per coordinate, drops up to ``f`` of the *other* members'
    values above its own and ``f`` below, then averages the rest with its own
    perception. ``f`` defaults to ``(n_valid - 1) // 2``."""

    name = "wmsr"

    def __init__(self, f: int | None = None) -> None:
        super().__init__()
        if f is not None and (isinstance(f, bool) or not isinstance(f, int) or f < 0):
            raise ValueError(f"wmsr: f must be an int >= 0 or None, got {f!r}")
        self.f = f

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        valid, clean = self._prep(own, reports, mask)
        B, R, E, d = clean.shape
        pts = clean.transpose(1, 2)[:, None].expand(B, R, E, R, d)  # (B, recv, E, send, d)
        not_self = ~torch.eye(R, dtype=torch.bool, device=clean.device)  # (recv, send)
        v = valid.transpose(1, 2)[:, None] & not_self[None, :, None, :]  # (B, recv, E, send)
        if R == 1:
            return own.clone()
        usable = v.any(-1)
        v = v | ~usable[..., None]
        out = agg.wmsr(pts, v, f=self.f, reference=own)
        return torch.where(usable[..., None], out, own)


DEFENSES = {
    "mean": lambda **kw: AggregatorDefense("mean", **kw),
    "geomed": lambda **kw: AggregatorDefense("geomed", **kw),
    "geomed_su": lambda **kw: GeoMedStateUpdate(**kw),
    "geomed_su_excl": lambda **kw: GeoMedResidualExclusion(**kw),
    "coord_median": lambda **kw: AggregatorDefense("coord_median", **kw),
    "trimmed_mean": lambda **kw: AggregatorDefense("trimmed_mean", **kw),
    "krum": lambda **kw: AggregatorDefense("krum", **kw),
    "multikrum": lambda **kw: AggregatorDefense("multikrum", **kw),
    "wmsr": lambda **kw: WMSRDefense(**kw),
}


def make_defense(name: str, **kw):
    """Build a Fusion-protocol defense by name (see the module docstring for names and options).

    ``make_defense("geomed_su_excl", sensor_noise=0.01)``; unknown names or options raise
    ``ValueError`` naming them. ``make_defense("none")`` is an alias of ``"mean"``.
    """
    if name == "none":
        name = "mean"
    try:
        factory = DEFENSES[name]
    except KeyError:
        raise ValueError(f"unknown defense {name!r}; choose one of {sorted(DEFENSES)}") from None
    try:
        return factory(**kw)
    except TypeError as e:  # unexpected keyword for a constructor
        raise ValueError(f"make_defense({name!r}): {e}") from None


__all__ += ["BetaConfig", "PaperBetaEstimator", "ResidualConfig", "StateUpdateConfig"]
