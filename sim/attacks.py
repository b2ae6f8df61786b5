"""Byzantine attacks on position reports.

A *report* is what one agent broadcasts about the absolute positions of the
entities it perceives. Liars (the malicious agents) corrupt their reports with
one of the attack models below; honest agents' reports are never changed.

Attack models (frozen dataclasses, each validated on construction):

- :class:`BiasAttack` — the paper's position bias: add ``b ~ N(mu, sigma)`` to
  every coordinate of every reported position, drawn fresh every step
  (paper: ``mu=500, sigma=1000``).
- :class:`ReplacementAttack` — the paper's position replacement: report a
  random position ``U(low, high)^d`` or ``N(mu, sigma)^d`` (or a fixed ``value``)
  instead of the truth.
- :class:`CollusionAttack` — all liars of an environment push every reported
  position by the same vector ``magnitude * direction`` (a random unit
  direction shared by the env's liars, redrawn each step, when ``direction``
  is ``None``).
- :class:`StealthyAttack` — "a little is enough" (ALIE, Baruch et al. 2019):
  liars report ``honest_mean + z * honest_std`` per coordinate, i.e. a shift
  scaled to the honest reporters' spread that stays inside it.
- :class:`OnOffAttack` — wraps another model and is active only
  ``on_steps`` out of every ``on_steps + off_steps`` steps.
- :class:`SelfPositionLie` — the liar reports its *own* position shifted by
  ``offset`` (+ optional ``N(0, sigma)`` jitter); all other entries are honest.

All models except :class:`SelfPositionLie` corrupt every entry of a liar's
report (its report of itself included).

:class:`AttackConfig` pairs a model with who lies: explicit agent indices or a
fraction of the scenario's swarm (cooperative navigation: all agents;
predator-prey: the predators), drawn per environment at each reset.

:func:`apply_attack` is the batched function used by the vectorized envs and
by the SITL's Byzantine vehicles. It takes torch tensors **or** numpy arrays
(numpy in, numpy out; the computation is done in torch either way) and a
``torch.Generator`` or ``numpy.random.Generator``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Union

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "ATTACK_MODELS",
    "AttackConfig",
    "AttackModel",
    "BiasAttack",
    "CollusionAttack",
    "OnOffAttack",
    "ReplacementAttack",
    "SelfPositionLie",
    "StealthyAttack",
    "MAX_ATTACK_ABS",
    "alie_z",
    "apply_attack",
    "attack_from_dict",
    "check_attack_dim",
    "check_attack_for_env",
    "n_liars",
    "sample_malicious",
]


MAX_ATTACK_ABS = 1e6
"""Largest magnitude accepted for any numeric attack field (world units; z in std units).

The paper's bias is ``N(500, 1000)``; 1e6 is 2000x that and keeps every corrupted
report, its square and sums over thousands of reporters finite in float32 (max ~3.4e38).
"""


def _check_finite(name: str, value: float) -> None:
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if abs(value) > MAX_ATTACK_ABS:
        raise ValueError(f"{name} must be within +-{MAX_ATTACK_ABS:g} (sim.attacks.MAX_ATTACK_ABS), got {value!r}")


def _check_vector(name: str, value: Any) -> tuple[float, ...]:
    if not isinstance(value, (tuple, list)) or len(value) == 0:
        raise ValueError(f"{name} must be a non-empty tuple of numbers, got {value!r}")
    for v in value:
        _check_finite(name, v)
    return tuple(float(v) for v in value)


@dataclass(frozen=True)
class BiasAttack:
    """Position bias (paper, §8): every reported coordinate gets ``+ N(mu, sigma)``, fresh each step."""

    mu: float = 500.0
    """Mean of the additive bias, in world units (paper: 500)."""
    sigma: float = 1000.0
    """Standard deviation of the additive bias, >= 0 (paper: 1000)."""
    kind: ClassVar[str] = "bias"

    def __post_init__(self) -> None:
        _check_finite("BiasAttack.mu", self.mu)
        _check_finite("BiasAttack.sigma", self.sigma)
        if self.sigma < 0:
            raise ValueError(f"BiasAttack.sigma must be >= 0, got {self.sigma}")


@dataclass(frozen=True)
class ReplacementAttack:
    """Position replacement (paper, §8.2.3): reported positions are replaced by random (or fixed) ones.

    ``distribution="uniform"`` (default) draws in-arena fakes ``U(low, high)^d``: plausible
    positions that no range check can reject.  ``distribution="normal"`` draws every
    coordinate from ``N(mu, sigma)``, the distribution the paper's Fig. 7 caption gives
    (``mu=500, sigma=1000``): unlike :class:`BiasAttack` the truth is discarded, not shifted.
    """

    low: float = -1.0
    """Lower bound of the uniform replacement box, per coordinate."""
    high: float = 1.0
    """Upper bound of the uniform replacement box, per coordinate (> low)."""
    value: tuple[float, ...] | None = None
    """If set, every reported position is replaced by this fixed point (length d) instead."""
    distribution: str = "uniform"
    """How random replacements are drawn: ``"uniform"`` = U(low, high) or ``"normal"`` = N(mu, sigma), per coordinate."""
    mu: float = 500.0
    """Mean of the normal replacement, world units (used with ``distribution="normal"``; paper: 500)."""
    sigma: float = 1000.0
    """Standard deviation of the normal replacement, >= 0 (used with ``distribution="normal"``; paper: 1000)."""
    kind: ClassVar[str] = "replacement"

    DISTRIBUTIONS: ClassVar[tuple[str, ...]] = ("uniform", "normal")

    def __post_init__(self) -> None:
        _check_finite("ReplacementAttack.low", self.low)
        _check_finite("ReplacementAttack.high", self.high)
        _check_finite("ReplacementAttack.mu", self.mu)
        _check_finite("ReplacementAttack.sigma", self.sigma)
        if not self.high > self.low:
            raise ValueError(f"ReplacementAttack.high must be > low, got low={self.low}, high={self.high}")
        if self.sigma < 0:
            raise ValueError(f"ReplacementAttack.sigma must be >= 0, got {self.sigma}")
        if self.distribution not in self.DISTRIBUTIONS:
            raise ValueError(f"ReplacementAttack.distribution must be one of {list(self.DISTRIBUTIONS)}, got {self.distribution!r}")
        if self.value is not None:
            if self.distribution != "uniform":
                raise ValueError("ReplacementAttack: give either a fixed 'value' or distribution='normal', not both")
            object.__setattr__(self, "value", _check_vector("ReplacementAttack.value", self.value))


@dataclass(frozen=True)
class CollusionAttack:
    """Colluding liars: every liar of an env shifts every reported position by the same vector."""

    magnitude: float = 1.0
    """Length of the shared shift, in world units (>= 0)."""
    direction: tuple[float, ...] | None = None
    """Shift direction (length d, normalised); None = a random unit direction per env, redrawn each step."""
    kind: ClassVar[str] = "colluding"

    def __post_init__(self) -> None:
        _check_finite("CollusionAttack.magnitude", self.magnitude)
        if self.magnitude < 0:
            raise ValueError(f"CollusionAttack.magnitude must be >= 0, got {self.magnitude}")
        if self.direction is not None:
            d = _check_vector("CollusionAttack.direction", self.direction)
            norm = math.sqrt(sum(x * x for x in d))
            if norm == 0:
                raise ValueError("CollusionAttack.direction must be non-zero")
            object.__setattr__(self, "direction", tuple(x / norm for x in d))


@dataclass(frozen=True)
class StealthyAttack:
    """ALIE-like stealthy shift: liars report ``honest_mean + z * max(honest_std, spread_floor)``."""

    z: float | None = None
    """Shift in units of the honest standard deviation; None = ALIE's z_max for R reporters and f liars."""
    spread_floor: float = 0.0
    """Lower bound on the honest std used for the shift (>= 0); with 0 and noiseless sensors the shift is 0."""
    kind: ClassVar[str] = "stealthy"

    def __post_init__(self) -> None:
        if self.z is not None:
            _check_finite("StealthyAttack.z", self.z)
        _check_finite("StealthyAttack.spread_floor", self.spread_floor)
        if self.spread_floor < 0:
            raise ValueError(f"StealthyAttack.spread_floor must be >= 0, got {self.spread_floor}")


@dataclass(frozen=True)
class SelfPositionLie:
    """The liar misreports only its own position: ``own + offset + N(0, sigma)``."""

    offset: tuple[float, ...] = (0.5, 0.5)
    """Shift of the liar's self-report (length d), world units."""
    sigma: float = 0.0
    """Std of extra Gaussian jitter per coordinate (>= 0), fresh each step."""
    kind: ClassVar[str] = "self_position"

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset", _check_vector("SelfPositionLie.offset", self.offset))
        _check_finite("SelfPositionLie.sigma", self.sigma)
        if self.sigma < 0:
            raise ValueError(f"SelfPositionLie.sigma must be >= 0, got {self.sigma}")


_Inner = Union[BiasAttack, ReplacementAttack, CollusionAttack, StealthyAttack, SelfPositionLie]


@dataclass(frozen=True)
class OnOffAttack:
    """Intermittent attack: ``inner`` is active when ``(t + phase) % (on_steps + off_steps) < on_steps``."""

    inner: _Inner = dataclasses.field(default_factory=BiasAttack)
    """The attack applied while "on" (any model except another OnOffAttack)."""
    on_steps: int = 5
    """Consecutive steps the attack is active (>= 1)."""
    off_steps: int = 5
    """Consecutive steps the liars report honestly (>= 0)."""
    phase: int = 0
    """Offset added to the step counter t before taking the period."""
    kind: ClassVar[str] = "on_off"

    def __post_init__(self) -> None:
        if not isinstance(self.inner, _INNER_TYPES):
            raise ValueError(f"OnOffAttack.inner must be one of {[c.kind for c in _INNER_TYPES]}, got {type(self.inner).__name__}")
        for name in ("on_steps", "off_steps", "phase"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"OnOffAttack.{name} must be an int, got {v!r}")
        if self.on_steps < 1:
            raise ValueError(f"OnOffAttack.on_steps must be >= 1, got {self.on_steps}")
        if self.off_steps < 0:
            raise ValueError(f"OnOffAttack.off_steps must be >= 0, got {self.off_steps}")


_INNER_TYPES = (BiasAttack, ReplacementAttack, CollusionAttack, StealthyAttack, SelfPositionLie)
AttackModel = Union[BiasAttack, ReplacementAttack, CollusionAttack, StealthyAttack, SelfPositionLie, OnOffAttack]
ATTACK_MODELS: dict[str, type] = {c.kind: c for c in (*_INNER_TYPES, OnOffAttack)}
"""Attack model classes by their ``kind`` name (the ``model`` key of scenario files)."""


@dataclass(frozen=True)
class AttackConfig:
    """Who lies and how. Give exactly one of ``malicious`` and ``fraction``."""

    model: AttackModel = dataclasses.field(default_factory=BiasAttack)
    """The attack model applied to the liars' reports."""
    malicious: tuple[int, ...] | None = None
    """Fixed liar agent indices (into ``agent_names``), the same in every env."""
    fraction: float | None = None
    """Fraction in [0, 1] of the swarm that lies, ``floor(fraction * n + 0.5)`` agents drawn per env at reset."""

    def __post_init__(self) -> None:
        if not isinstance(self.model, tuple(ATTACK_MODELS.values())):
            raise ValueError(f"AttackConfig.model must be one of {sorted(ATTACK_MODELS)}, got {type(self.model).__name__}")
        if (self.malicious is None) == (self.fraction is None):
            raise ValueError("AttackConfig: give exactly one of 'malicious' (agent indices) and 'fraction'")
        if self.malicious is not None:
            if isinstance(self.malicious, np.ndarray):
                object.__setattr__(self, "malicious", tuple(self.malicious.tolist()))
            if not isinstance(self.malicious, (tuple, list)) or not all(
                isinstance(i, numbers.Integral) and not isinstance(i, (bool, np.bool_)) and i >= 0 for i in self.malicious
            ):
                raise ValueError(f"AttackConfig.malicious must be a tuple of agent indices >= 0, got {self.malicious!r}")
            mal = tuple(int(i) for i in self.malicious)  # numpy / torch-free plain ints
            if len(set(mal)) != len(mal):
                raise ValueError(f"AttackConfig.malicious has duplicate indices: {self.malicious!r}")
            object.__setattr__(self, "malicious", mal)
        if self.fraction is not None:
            _check_finite("AttackConfig.fraction", self.fraction)
            if not 0.0 <= self.fraction <= 1.0:
                raise ValueError(f"AttackConfig.fraction must be in [0, 1], got {self.fraction}")


def _parts(model: AttackModel, where: str) -> Iterator[tuple[_Inner, str]]:
    """The model itself, or an on-off model's inner one, with its field path prefix."""
    if isinstance(model, OnOffAttack):
        yield model.inner, f"{where}.inner"
    else:
        yield model, where


def check_attack_dim(cfg: AttackConfig | AttackModel, d: int, where: str = "attack") -> None:
    """Raise ``ValueError`` naming the field (``where.value`` ...) when a vector field's length is not ``d``.

    :class:`ReplacementAttack` ``value``, :class:`CollusionAttack` ``direction`` and
    :class:`SelfPositionLie` ``offset`` must have one number per coordinate of the
    reports (the batched scenarios are 2-D).
    """
    model = cfg.model if isinstance(cfg, AttackConfig) else cfg
    for m, w in _parts(model, where):
        for name in ("value", "direction", "offset"):
            v = getattr(m, name, None)
            if v is not None and len(v) != d:
                raise ValueError(f"{w}.{name} has {len(v)} coordinates, the reports have d={d}: give {d} numbers, got {list(v)}")


def check_attack_for_env(cfg: AttackConfig | AttackModel, d: int, sensor_noise: float, where: str = "attack") -> None:
    """Checks an attack against the environment it is used in, naming the field on error.

    - vector fields must have ``d`` coordinates (:func:`check_attack_dim`);
    - :class:`StealthyAttack` with ``spread_floor = 0`` and noise-free sensors would be a
      no-op (every honest report is exact, so ``z * honest std`` is 0): that is an error,
      asking for ``sensor_noise > 0`` or a positive ``spread_floor``.
    """
    check_attack_dim(cfg, d, where)
    model = cfg.model if isinstance(cfg, AttackConfig) else cfg
    for m, w in _parts(model, where):
        if isinstance(m, StealthyAttack) and m.spread_floor == 0 and sensor_noise <= 0:
            raise ValueError(
                f"{w}.spread_floor: a stealthy attack shifts by z * honest std, which is 0 with sensor_noise=0 "
                "(every honest report is exact), so it would do nothing; set sensor_noise > 0 or "
                f"{w}.spread_floor > 0 (e.g. 0.05 world units)"
            )


def n_liars(fraction: float, n: int) -> int:
    """Number of liars for ``fraction`` of ``n`` agents: ``floor(fraction * n + 0.5)``."""
    return int(math.floor(fraction * n + 0.5))


def sample_malicious(
    cfg: AttackConfig,
    n_envs: int,
    n_agents: int,
    candidates: Tensor,
    generator: torch.Generator | None,
    device: torch.device | str = "cpu",
) -> Tensor:
    """The liar mask for every env.

    Args:
        cfg: the attack config.
        n_envs: B.
        n_agents: N.
        candidates: ``(C,)`` int64 agent indices eligible to lie under ``fraction``.
        generator: torch RNG for the per-env draw.
    Returns:
        ``(B, N)`` bool, True = liar.
    """
    mask = torch.zeros(n_envs, n_agents, dtype=torch.bool, device=device)
    if cfg.malicious is not None:
        bad = [i for i in cfg.malicious if i >= n_agents]
        if bad:
            raise ValueError(f"AttackConfig.malicious: indices {bad} out of range for {n_agents} agents")
        if cfg.malicious:
            mask[:, list(cfg.malicious)] = True
        return mask
    assert cfg.fraction is not None
    candidates = candidates.to(device)
    k = n_liars(cfg.fraction, int(candidates.numel()))
    if k == 0:
        return mask
    keys = torch.rand(n_envs, candidates.numel(), generator=generator, device=device)
    chosen = candidates[keys.argsort(dim=1)[:, :k]]  # (B, k)
    mask.scatter_(1, chosen, True)
    return mask


def alie_z(n_reporters: Tensor | int, n_malicious: Tensor | int) -> Tensor:
    """ALIE's z_max: ``s = floor(n/2 + 1) - f``, ``z = Phi^-1((n - s) / n)`` (clamped to a finite range)."""
    n = torch.as_tensor(n_reporters, dtype=torch.float64)
    f = torch.as_tensor(n_malicious, dtype=torch.float64)
    s = torch.floor(n / 2 + 1) - f
    p = ((n - s) / n.clamp(min=1)).clamp(1e-6, 1 - 1e-6)
    return torch.special.ndtri(p)


def _torch_generator(generator: torch.Generator | np.random.Generator | None, device: torch.device) -> torch.Generator | None:
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    if isinstance(generator, np.random.Generator):
        g = torch.Generator(device=device)
        g.manual_seed(int(generator.integers(0, 2**63 - 1)))
        return g
    raise TypeError(f"generator must be a torch.Generator or numpy.random.Generator, got {type(generator).__name__}")


def _active(model: OnOffAttack, t: Tensor | int, n_envs: int, device: torch.device) -> Tensor:
    """``(B,)`` bool: is the on-off attack active at step t."""
    tt = torch.as_tensor(t, device=device).to(torch.int64).expand(n_envs)
    return (tt + model.phase) % (model.on_steps + model.off_steps) < model.on_steps


def _corrupt(
    reports: Tensor, malicious: Tensor, model: _Inner, g: torch.Generator | None, self_entity: Tensor | None
) -> Tensor:
    """Corrupted reports: honest rows copied unchanged, liar rows rewritten (only liar rows draw noise)."""
    B, R, E, d = reports.shape
    dev, dt = reports.device, reports.dtype
    bi, ri = torch.nonzero(malicious, as_tuple=True)  # (K,), (K,): the liar rows
    K = bi.numel()
    out = reports.clone()
    if K == 0:
        return out
    rows = reports[bi, ri]  # (K, E, d)
    if isinstance(model, BiasAttack):
        new = rows + (torch.randn((K, E, d), generator=g, device=dev, dtype=dt) * model.sigma + model.mu)
    elif isinstance(model, ReplacementAttack):
        if model.value is not None:
            if len(model.value) != d:
                raise ValueError(f"ReplacementAttack.value has {len(model.value)} coordinates, reports have d={d}")
            new = torch.tensor(model.value, device=dev, dtype=dt).expand(K, E, d)
        elif model.distribution == "normal":
            new = torch.randn((K, E, d), generator=g, device=dev, dtype=dt) * model.sigma + model.mu
        else:
            u = torch.rand((K, E, d), generator=g, device=dev, dtype=dt)
            new = model.low + (model.high - model.low) * u
    elif isinstance(model, CollusionAttack):
        if model.direction is not None:
            if len(model.direction) != d:
                raise ValueError(f"CollusionAttack.direction has {len(model.direction)} coordinates, reports have d={d}")
            shift = torch.tensor(model.direction, device=dev, dtype=dt).expand(B, d)
        else:
            v = torch.randn(B, d, generator=g, device=dev, dtype=dt)  # one direction per env, shared by its liars
            shift = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp(min=1e-12)
        new = rows + (model.magnitude * shift)[bi, None, :]
    elif isinstance(model, StealthyAttack):
        honest = (~malicious).to(dt)  # (B, R)
        n_h = honest.sum(1)  # (B,)
        # envs with no honest reporter: use everyone's (true) reports as the reference
        w = torch.where((n_h > 0)[:, None], honest, torch.ones_like(honest))
        w = (w / w.sum(1, keepdim=True))[:, :, None, None]
        mean = (w * reports).sum(1)  # (B, E, d)
        std = ((w * (reports - mean.unsqueeze(1)) ** 2).sum(1)).sqrt().clamp(min=model.spread_floor)
        if model.z is None:
            z = alie_z(R, malicious.sum(1)).to(device=dev, dtype=dt)[bi, None, None]
        else:
            z = model.z
        new = mean[bi] + z * std[bi]
    elif isinstance(model, SelfPositionLie):
        if len(model.offset) != d:
            raise ValueError(f"SelfPositionLie.offset has {len(model.offset)} coordinates, reports have d={d}")
        if self_entity is None:
            if E != 1:
                raise ValueError("SelfPositionLie needs self_entity (R,) when reports hold more than one entity")
            self_entity = torch.zeros(R, dtype=torch.int64, device=dev)
        self_entity = torch.as_tensor(self_entity, device=dev, dtype=torch.int64)
        if self_entity.shape != (R,) or (self_entity < 0).any() or (self_entity >= E).any():
            raise ValueError(f"self_entity must be (R,)={R} indices in [0, {E}), got {tuple(self_entity.shape)}")
        shift = torch.tensor(model.offset, device=dev, dtype=dt).expand(K, d)
        if model.sigma > 0:
            shift = shift + model.sigma * torch.randn((K, d), generator=g, device=dev, dtype=dt)
        new = rows.clone()
        k = torch.arange(K, device=dev)
        new[k, self_entity[ri]] = rows[k, self_entity[ri]] + shift
    else:
        raise TypeError(f"unknown attack model {type(model).__name__}")
    out[bi, ri] = new
    return out


def apply_attack(
    reports: Tensor | np.ndarray,
    malicious: Tensor | np.ndarray,
    cfg: AttackConfig | AttackModel,
    generator: torch.Generator | np.random.Generator | None = None,
    t: int | Tensor = 0,
    *,
    self_entity: Tensor | np.ndarray | None = None,
) -> Tensor | np.ndarray:
    """Corrupt the liars' reports; honest reporters' rows are returned bit-identical.

    Args:
        reports: ``(B, R, E, d)`` reported absolute positions: B envs (or swarms),
            R reporters, E entities, d coordinates. Torch tensor or numpy array.
        malicious: ``(B, R)`` bool, True = that reporter lies.
        cfg: an :class:`AttackConfig` (its ``model`` is used) or an attack model.
        generator: ``torch.Generator`` (on the reports' device) or
            ``numpy.random.Generator`` (seeds a fresh torch generator from it);
            None uses torch's default generator (never seeded here).
        t: step counter, int or ``(B,)``; used by :class:`OnOffAttack`.
        self_entity: ``(R,)`` int, the entity index of each reporter itself (for
            :class:`SelfPositionLie`); may be omitted when E == 1 (a vehicle
            reporting only its own position).

    Returns:
        ``(B, R, E, d)`` corrupted reports, same type (numpy in, numpy out),
        dtype and device as ``reports``. Inputs are not modified.
    """
    as_numpy = isinstance(reports, np.ndarray)
    rep = torch.from_numpy(np.ascontiguousarray(reports)) if as_numpy else reports
    if not isinstance(rep, Tensor) or rep.dim() != 4 or not rep.is_floating_point():
        raise ValueError(f"reports must be a float (B, R, E, d) tensor/array, got {getattr(reports, 'shape', type(reports))}")
    mal = torch.as_tensor(malicious, device=rep.device)
    if mal.dtype != torch.bool or mal.shape != rep.shape[:2]:
        raise ValueError(f"malicious must be a bool (B, R)={tuple(rep.shape[:2])} mask, got {mal.dtype} {tuple(mal.shape)}")
    if self_entity is not None and isinstance(self_entity, np.ndarray):
        self_entity = torch.from_numpy(self_entity)
    model = cfg.model if isinstance(cfg, AttackConfig) else cfg
    g = _torch_generator(generator, rep.device)
    B = rep.shape[0]
    if isinstance(model, OnOffAttack):
        mal = mal & _active(model, t, B, rep.device)[:, None]
        model = model.inner
    out = _corrupt(rep, mal, model, g, self_entity)
    return out.numpy() if as_numpy else out


def attack_from_dict(data: Mapping[str, Any], where: str = "attack") -> AttackConfig:
    """Build an :class:`AttackConfig` from a plain mapping (e.g. a scenario file's ``[attack]`` table).

    Keys: ``model`` (one of :data:`ATTACK_MODELS`), ``malicious`` or ``fraction``, the
    chosen model's fields, and for ``on_off`` an ``inner`` table with its own ``model``.
    Unknown keys raise ``ValueError`` naming the field (``where.key``).
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{where} must be a table, got {type(data).__name__}")
    d = dict(data)
    model = _model_from_dict(d, where, top=True)
    who = {k: d.pop(k) for k in ("malicious", "fraction") if k in d}
    if d:
        raise ValueError(f"{where}.{sorted(d)[0]}: unknown field for attack model {model.kind!r}")
    if "malicious" in who and isinstance(who["malicious"], list):
        who["malicious"] = tuple(who["malicious"])
    try:
        return AttackConfig(model=model, **who)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def _model_from_dict(d: dict[str, Any], where: str, top: bool) -> AttackModel:
    kind = d.pop("model", None)
    if kind not in ATTACK_MODELS:
        raise ValueError(f"{where}.model must be one of {sorted(ATTACK_MODELS)}, got {kind!r}")
    cls = ATTACK_MODELS[kind]
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key in list(d):
        if key in names:
            kwargs[key] = d.pop(key)
    if not top and d:
        raise ValueError(f"{where}.{sorted(d)[0]}: unknown field for attack model {kind!r}")
    if cls is OnOffAttack and "inner" in kwargs:
        inner = kwargs["inner"]
        if not isinstance(inner, Mapping):
            raise ValueError(f"{where}.inner must be a table with its own 'model'")
        inner = dict(inner)
        if inner.get("model") == "on_off":
            raise ValueError(f"{where}.inner.model: on_off cannot be nested")
        kwargs["inner"] = _model_from_dict(inner, f"{where}.inner", top=False)
    for key, val in list(kwargs.items()):
        if isinstance(val, list):
            kwargs[key] = tuple(val)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: {exc}") from None
