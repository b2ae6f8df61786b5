"""Defenses that satisfy ``sim.comm.Fusion`` (see docs/ARCHITECTURE.md), and ``make_defense``.

Every defense is called as ``fusion(own, reports, mask)``:

- ``own (B, R, E, d)``: each team member's own (honest) perception,
- ``reports (B, R, E, d)``: what each member broadcast (liars' corrupted),
- ``mask (B, R)`` bool or None: True = that reporter's message arrived; or ``(B, R, E)``
  under partial sensing (``sim.comm.SensingConfig``): True = reporter r's report of
  entity e exists, which is also receiver r's own view of e (elsewhere ``own`` holds the
  env's "nothing known" value),

and returns ``(B, R, E, d)``: each member's fused estimate of every entity.
Reports that are NaN/inf are dropped (treated as not arrived for that entity) and
counted in ``defense.n_dropped``.  Where no report of an entity is usable, a member
falls back to its own perception.  The state-update defenses blend a member's own
perception in only where it has its own view.  ``reset(env_mask (B,) | None)`` clears
per-episode state (only the stateful defenses have any).

Names for :func:`make_defense`:

================  ====================================================================
own               own perception only (no communication: the trivial defense)
mean              mean of the arrived reports (the simulator's no-defense baseline)
mean_su           mean + the paper's state update (an ablation)
geomed            geometric median of the arrived reports
geomed_su         geometric median + the paper's state update (Algorithm 1 line 21);
                  ``beta``: a number, or ``"flags"`` (:class:`FlagBetaEstimator`);
                  ``quorum``: f or ``"beta"``, fuse only entities with >= 2f+1 reports
geomed_su_excl    + residual scoring (Lemma 1 threshold, CUSUM over entities and time)
                  and exclusion of suspects from the median (lines 14-15); ``quorum``: f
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
    FlagBetaEstimator,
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
    "OwnOnly",
    "StateUpdateDefense",
    "WMSRDefense",
]


def _check_inputs(own: Tensor, reports: Tensor, mask: Tensor | None, where: str) -> tuple[Tensor, Tensor, Tensor | None]:
    """Validate and return ``(valid (B, R, E) bool, clean reports (B, R, E, d), own_view (B, R, E) bool | None)``.

    ``own_view`` is the entity-level mask (partial sensing) or None (every member sees everything)."""
    if not isinstance(reports, Tensor) or reports.ndim != 4 or not reports.is_floating_point():
        raise ValueError(f"{where}: reports must be a float (B, R, E, d) tensor, got {getattr(reports, 'shape', type(reports))}")
    if not isinstance(own, Tensor) or own.shape != reports.shape:
        raise ValueError(f"{where}: own must have reports' shape {tuple(reports.shape)}, got {getattr(own, 'shape', None)}")
    B, R, E = reports.shape[:3]
    if mask is not None and (not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.shape not in ((B, R), (B, R, E))):
        raise ValueError(f"{where}: mask must be a bool (B, R)={(B, R)} or (B, R, E)={(B, R, E)} tensor or None, "
                         f"got {getattr(mask, 'dtype', type(mask))} {tuple(getattr(mask, 'shape', ()))}")
    own_view = mask if mask is not None and mask.ndim == 3 else None
    if mask is not None and mask.ndim == 2:
        mask = mask[:, :, None].expand(B, R, E)
    if bool(torch.isfinite(reports.sum())):  # fast path: one reduction (huge values take the slow path)
        if mask is None:
            return torch.ones((), dtype=torch.bool, device=reports.device).expand(B, R, E), reports, own_view
        return mask, reports, own_view
    finite = torch.isfinite(reports).all(-1)  # (B, R, E)
    valid = finite if mask is None else finite & mask
    if not bool(finite.all()):
        reports = torch.where(finite[..., None], reports, torch.zeros((), dtype=reports.dtype, device=reports.device))
    return valid, reports, own_view


class _Base:
    name = "base"

    def __init__(self) -> None:
        self.n_dropped = 0
        """Reports (reporter, entity) dropped because they were NaN/inf."""

    def _prep(self, own, reports, mask):
        """-> ``(valid (B, R, E), clean reports, own_view (B, R, E) | None)``; counts dropped reports."""
        valid, clean, own_view = _check_inputs(own, reports, mask, type(self).__name__)
        if clean is not reports:
            bad = ~torch.isfinite(reports).all(-1)
            self.n_dropped += int((bad if own_view is None else bad & own_view).sum())
        return valid, clean, own_view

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


def _check_quorum(quorum, where: str, *, allow_beta: bool):
    """``quorum``: None (off), an int f >= 0 (the assumed number of liars), or ``"beta"`` (f = the
    rounded beta estimate of each env) where ``allow_beta``."""
    if quorum is None or (allow_beta and quorum == "beta"):
        return quorum
    if isinstance(quorum, bool) or not isinstance(quorum, int) or quorum < 0:
        extra = ", 'beta'" if allow_beta else ""
        raise ValueError(f"{where}: quorum must be None, an int f >= 0{extra}; got {quorum!r}")
    return quorum


def _quorum_met(k: Tensor, f) -> Tensor:
    """``(B, E)`` bool: at least ``2f + 1`` of the entity's ``k (B, E)`` reports arrived, so that they outvote
    f liars (the breakdown bound of any median). ``f``: int or ``(B,)`` tensor (per env)."""
    need = 2 * torch.as_tensor(f, device=k.device) + 1
    if need.ndim == 1:
        need = need[:, None]
    return k >= need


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
        valid, clean, _ = self._prep(own, reports, mask)
        if self.name == "mean" and bool(valid.all()):
            return clean.mean(1, keepdim=True).expand_as(own)
        cons, usable = _consensus(self._fn, clean, valid, **self.options)
        return _broadcast(cons, usable, own)


class OwnOnly(_Base):
    """No communication: every member keeps its own perception (where it has none, the env's
    "nothing known" value). The trivial defense every other one must beat where sensing is partial."""

    name = "own"

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        self._prep(own, reports, mask)
        return own


@dataclass(frozen=True)
class StateUpdateConfig:
    """Options of the state-update defenses (``geomed_su``, ``mean_su``)."""

    beta: float = 0.0
    """Fixed estimate of the number of Byzantine agents (clamped to [0, min(N/2, N-1)]);
    replaced per env by ``set_beta`` or by an estimator passed as ``estimator``."""

    def __post_init__(self) -> None:
        if isinstance(self.beta, bool) or not isinstance(self.beta, (int, float)) or not (self.beta >= 0) or self.beta == float("inf"):
            raise ValueError(f"StateUpdateConfig.beta must be a finite number >= 0, got {self.beta!r}")


_RESIDUAL_FIELDS = tuple(f for f in ResidualConfig.__dataclass_fields__)


class StateUpdateDefense(_Base):
    """A consensus + the paper's state update (Algorithm 1 line 21)::

        s_hat_i = (1+beta)/N * own_i + (N-beta-1)/N * consensus(arrived reports)

    N is the number of reports of that entity that arrived; the blend applies only where
    member i has its own view of the entity (partial sensing), elsewhere it gets the
    consensus. beta comes from, in order: the ``estimator`` (``beta="flags"`` builds a
    :class:`FlagBetaEstimator` from the ``ResidualConfig`` options, e.g. ``sensor_noise``;
    a :class:`PaperBetaEstimator` is fed rewards by the resilient learner), the last
    ``set_beta(...)``, else the fixed ``beta``. An estimator with ``observe`` sees every
    step's reports and consensus before beta is read. The paper's line 14 drops beta agents
    from the median but names no rule for which; this defense keeps them all (see
    ``geomed_su_excl`` for a rule).

    ``quorum`` (beyond the paper, for partial sensing): trust an entity's consensus only where
    at least ``2f + 1`` of its reports arrived, so that an honest majority is possible with f
    liars; elsewhere a member keeps its own perception (its own view, or "nothing known").
    ``quorum=f`` (an int) assumes f liars; ``quorum="beta"`` takes f = round(beta), the run's
    own estimate, per env. None (default) fuses whatever arrived.
    """

    name = "su"

    def __init__(self, aggregator: str = "geomed", beta: float | str = 0.0, estimator=None, quorum=None,
                 **options) -> None:
        super().__init__()
        self.quorum = _check_quorum(quorum, f"{aggregator}_su", allow_beta=True)
        if aggregator not in _AGG_OPTIONS:
            raise ValueError(f"state update: unknown aggregator {aggregator!r}; choose one of {sorted(_AGG_OPTIONS)}")
        self.name = f"{aggregator}_su"
        residual = {k: options.pop(k) for k in list(options) if k in _RESIDUAL_FIELDS}
        bad = sorted(set(options) - set(_AGG_OPTIONS[aggregator]))
        if bad:
            valid = ["beta", "estimator", "quorum", *_AGG_OPTIONS[aggregator], *_RESIDUAL_FIELDS]
            raise ValueError(f"{self.name}: unknown option(s) {bad}; valid: {valid}")
        if beta == "flags":
            if estimator is not None:
                raise ValueError(f"{self.name}: give beta='flags' or an estimator, not both")
            estimator = FlagBetaEstimator(**residual)
            beta = 0.0
        elif residual:
            raise ValueError(f"{self.name}: options {sorted(residual)} apply only with beta='flags'")
        if isinstance(beta, str):
            raise ValueError(f"{self.name}: beta must be a number >= 0 or 'flags', got {beta!r}")
        self.cfg = StateUpdateConfig(beta=beta)
        if estimator is not None and not (callable(getattr(estimator, "beta", None)) and callable(getattr(estimator, "reset", None))):
            raise ValueError(f"{self.name}: estimator must have beta() and reset() (FlagBetaEstimator, PaperBetaEstimator), "
                             f"got {type(estimator).__name__}")
        self.estimator = estimator
        self.aggregator = aggregator
        self.options = options
        self._fn = agg.AGGREGATORS[aggregator]
        self._beta: Tensor | float = float(beta)

    @property
    def geomed_options(self) -> dict:
        return self.options

    def set_beta(self, beta) -> None:
        """beta: float or ``(B,)`` tensor (used until the next ``set_beta``)."""
        t = torch.as_tensor(beta)
        if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
            raise ValueError(f"set_beta: beta must be finite and >= 0, got {beta!r}")
        self._beta = t if t.ndim else float(t)

    def current_beta(self):
        return self.estimator.beta() if self.estimator is not None else self._beta

    def suspects(self) -> Tensor:
        """``(B, R)`` bool: the reporters the estimator counts (only with ``beta="flags"``)."""
        fn = getattr(self.estimator, "suspects", None)
        if fn is None:
            raise RuntimeError(f"{self.name}.suspects: only with a flag estimator (beta='flags')")
        return fn()

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        valid, clean, own_view = self._prep(own, reports, mask)
        cons, usable = _consensus(self._fn, clean, valid, **self.options)
        observe = getattr(self.estimator, "observe", None)
        if observe is not None:
            observe(clean, cons if self.aggregator == "geomed" else None, valid)
        k = valid.sum(1)  # (B, E) reports per entity
        n = k.to(own.dtype)[:, None, :, None]  # (B, 1, E, 1)
        beta = self.current_beta()
        if isinstance(beta, Tensor):
            beta = beta.to(device=own.device, dtype=own.dtype).reshape(-1, 1, 1, 1)
        out = state_update(own, cons[:, None], beta, n)
        if own_view is not None:
            out = torch.where(own_view[..., None], out, cons[:, None].expand_as(out))
        if self.quorum is not None:
            f = self.quorum if self.quorum != "beta" else torch.floor(torch.as_tensor(beta, dtype=own.dtype).reshape(-1) + 0.5)
            usable = usable & _quorum_met(k, f)
        return torch.where(usable[:, None, :, None], out, own)

    def reset(self, env_mask: Tensor | None = None) -> None:
        if self.estimator is not None:
            self.estimator.reset(env_mask)


class GeoMedStateUpdate(StateUpdateDefense):
    """Geometric-median consensus + the paper's state update (Algorithm 1 line 21), the
    resilient learner's defense; see :class:`StateUpdateDefense`."""

    name = "geomed_su"

    def __init__(self, beta: float | str = 0.0, estimator=None, quorum=None, **options) -> None:
        super().__init__("geomed", beta=beta, estimator=estimator, quorum=quorum, **options)


class GeoMedResidualExclusion(_Base):
    """Geometric median + residual scoring and exclusion (+ state update).

    Each step: (1) median over arrived reports of reporters not currently excluded;
    (2) every arrived report is flagged per entity when its distance to that median
    exceeds the Lemma-1 threshold ``(1 + C_alpha) * r``; (3) flags feed a per-env,
    per-reporter CUSUM (:class:`ResidualScorer`); reporters above the alarm are
    excluded (fewer than half), and where the excluded set changed the median is
    recomputed without them; (4) optionally the paper's state update with
    ``beta = max(beta, number excluded)``.

    ``quorum=f`` (an int, the assumed number of liars; None = off): trust an entity's consensus
    only where its trusted reports can outvote the liars not yet excluded, i.e. at least
    ``2 * max(f - excluded, 0) + 1`` of them arrived; elsewhere a member keeps its own perception.
    Once the scorer has named every liar, every report counts again.

    ``suspects() -> (B, R)`` names the currently excluded reporters; ``scorer`` holds
    the CUSUM and the cumulative flag counts; ``last_flags (B, R, E)``.
    """

    name = "geomed_su_excl"

    def __init__(self, *, state_update: bool = True, beta: float = 0.0, beta_from_exclusions: bool = False, tol=None,
                 max_iter: int = 200, quorum: int | None = None, **residual) -> None:
        super().__init__()
        self.quorum = _check_quorum(quorum, "geomed_su_excl", allow_beta=False)
        check_config_kwargs(ResidualConfig, residual, "geomed_su_excl")
        self.cfg = ResidualConfig(**residual)
        StateUpdateConfig(beta=beta)
        for name, v in (("state_update", state_update), ("beta_from_exclusions", beta_from_exclusions)):
            if not isinstance(v, bool):
                raise ValueError(f"geomed_su_excl: {name} must be a bool, got {v!r}")
        self.use_state_update = state_update
        self.beta_from_exclusions = beta_from_exclusions
        self.beta = float(beta)
        self.geomed_options = {"tol": tol, "max_iter": max_iter}
        self.scorer = ResidualScorer(self.cfg)
        self.excluded: Tensor | None = None
        self.last_flags: Tensor | None = None
        self._last_beta: Tensor | None = None

    def suspects(self) -> Tensor:
        """``(B, R)`` bool, reporters excluded from the consensus at the last step."""
        if self.excluded is None:
            raise RuntimeError("geomed_su_excl.suspects: no step taken yet")
        return self.excluded.clone()

    def current_beta(self):
        """``(B,)`` the beta of the last step's state update."""
        return self._last_beta if self._last_beta is not None else self.beta

    def __call__(self, own: Tensor, reports: Tensor, mask: Tensor | None = None) -> Tensor:
        valid, clean, own_view = self._prep(own, reports, mask)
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
        k_trusted = (valid & ~new[:, :, None]).sum(1)  # (B, E) reports of the reporters not excluded
        if self.quorum is not None:
            f = (self.quorum - new.sum(-1)).clamp_min(0)  # (B,) liars that may still be among the trusted
            usable = usable & _quorum_met(k_trusted, f)
        if not self.use_state_update:
            self._last_beta = None
            return _broadcast(cons, usable, own)
        if self.beta_from_exclusions:  # the paper's weights with beta = #excluded, N = arrived reports
            n = valid.sum(1).to(own.dtype)[:, None, :, None]
            beta = torch.clamp(new.sum(-1).to(own.dtype), min=self.beta)
        else:  # the excluded are out of the median: blend with N = trusted reports and the fixed beta
            n = k_trusted.to(own.dtype)[:, None, :, None]
            beta = torch.full((B,), self.beta, dtype=own.dtype, device=own.device)
        self._last_beta = beta
        out = state_update(own, cons[:, None], clamp_beta(beta.reshape(B, 1, 1, 1), n), n)
        if own_view is not None:
            out = torch.where(own_view[..., None], out, cons[:, None].expand_as(out))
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
        valid, clean, own_view = self._prep(own, reports, mask)
        if own_view is not None:
            raise ValueError("wmsr trims around each member's own value; it needs full sensing (a (B, R) mask or None)")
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
    "own": lambda **kw: OwnOnly(**kw),
    "mean": lambda **kw: AggregatorDefense("mean", **kw),
    "mean_su": lambda **kw: StateUpdateDefense("mean", **kw),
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


__all__ += ["BetaConfig", "FlagBetaEstimator", "PaperBetaEstimator", "ResidualConfig", "StateUpdateConfig"]
