"""The paper's resilience steps (Algorithm 1) and a residual-based reporter scorer.

- :func:`state_update` — Algorithm 1 line 21,
  ``s_hat = (1+beta)/N * own + (N-beta-1)/N * consensus``, beta clamped to
  ``[0, min(N/2, N-1)]`` (line 13's range, and both weights stay >= 0).
- :class:`PaperBetaEstimator` — lines 10-13: ``rho = r_avg - pen_avg`` and
  ``beta = f(rho, N)``.  The paper gives only f's signature and range
  (``beta in [0, N/2]``) and says low rewards / high penalties mean more
  Byzantine agents.  We use the simplest f with those properties, a clipped
  linear map between two calibration points::

      f(rho, N) = clip( N/2 * (rho_clean - rho) / (rho_clean - rho_attacked), 0, N/2 )

  ``rho_clean`` is the rho of an attack-free run, ``rho_attacked`` the rho when half
  the swarm lies (both measured by the user for a scenario).  ``integer=True``
  floors beta so that line 14's "median of N - beta agents" is well defined.
- :class:`ResidualScorer` — beyond the paper (beta says how many liars, not who):
  a report is *flagged* for an entity when it lies farther than
  ``(1 + C_alpha) * r`` from the geometric median (Lemma 1: with fewer than
  ``alpha*N`` liars the median is within ``C_alpha * r`` of any ball of radius r
  holding the honest reports, so an honest report is within ``(1 + C_alpha) r`` of
  it; r is the ``quantile`` radius of the sensor noise).  Flags are accumulated
  over entities and time as a CUSUM of the Bernoulli log-likelihood ratio
  (honest flag rate ``p_honest``, liar rate ``p_liar``); a reporter whose CUSUM
  exceeds ``alarm`` is a suspect.  State is per env and cleared by
  ``reset(env_mask)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from sim.checks import check_number

__all__ = [
    "c_alpha",
    "noise_radius",
    "lemma1_threshold",
    "state_update",
    "clamp_beta",
    "paper_beta",
    "BetaCalibration",
    "BetaConfig",
    "FlagBetaEstimator",
    "PaperBetaEstimator",
    "calibrated_beta",
    "ResidualConfig",
    "ResidualScorer",
    "check_config_kwargs",
]


def check_config_kwargs(cls, kw: dict, where: str) -> None:
    """Raise ``ValueError`` naming any key of ``kw`` that is not a field of dataclass ``cls``."""
    names = {f.name for f in fields(cls)}
    bad = sorted(set(kw) - names)
    if bad:
        raise ValueError(f"{where}: unknown option(s) {bad}; valid: {sorted(names)}")


def c_alpha(alpha: float) -> float:
    """Lemma 1's constant ``C_alpha = (1 - alpha) / sqrt(1 - 2 alpha)``, alpha in (0, 1/2)."""
    check_number("alpha", alpha, 0.0, 0.5, low_open=True, high_open=True)
    return (1.0 - alpha) / math.sqrt(1.0 - 2.0 * alpha)


@functools.lru_cache(maxsize=256)
def noise_radius(sigma: float, d: int, quantile: float = 0.999) -> float:
    """Radius r holding an isotropic N(0, sigma^2 I_d) report with probability ``quantile``:
    ``sigma * sqrt(chi2_d.ppf(quantile))`` (3.72 sigma for d=2, q=0.999)."""
    check_number("sigma", sigma, 0.0)
    check_number("quantile", quantile, 0.0, 1.0, low_open=True, high_open=True)
    # chi2_d.ppf(q) = 2 P^-1(d/2, q) (P the regularised lower incomplete gamma): scipy.special has it and imports in a
    # third of scipy.stats' time (~0.7 vs ~2 CPU-s, paid by every process that starts a gateway)
    from scipy.special import gammaincinv

    return float(sigma * math.sqrt(2.0 * gammaincinv(0.5 * d, quantile)))


def lemma1_threshold(sigma: float, d: int, *, alpha: float = 0.4, quantile: float = 0.999, r_min: float = 1e-3) -> float:
    """Residual threshold ``(1 + C_alpha) * max(r, r_min)`` with ``r = noise_radius(sigma, d, quantile)``."""
    return (1.0 + c_alpha(alpha)) * max(noise_radius(sigma, d, quantile), r_min)


def clamp_beta(beta, n) -> Tensor:
    """Clamp beta to ``[0, min(n/2, n-1)]`` (tensor in, tensor out; n int or tensor)."""
    beta = torch.as_tensor(beta)
    if not beta.is_floating_point():
        beta = beta.to(torch.float32)
    n = torch.as_tensor(n, dtype=beta.dtype, device=beta.device)
    hi = torch.minimum(n / 2, (n - 1).clamp_min(0))
    return torch.maximum(torch.minimum(beta, hi), torch.zeros_like(hi))


def state_update(own: Tensor, consensus: Tensor, beta, n) -> Tensor:
    """Algorithm 1 line 21: ``(1+beta)/N * own + (N-beta-1)/N * consensus``.

    Args:
        own: ``(B, R, E, d)`` each member's direct observation.
        consensus: ``(B, R or 1, E, d)`` the consensus (indirect observations).
        beta: float, ``(B,)`` or broadcastable to own, the estimated number of Byzantine
            agents (clamped, see :func:`clamp_beta`).
        n: int, ``(B,)`` or broadcastable to own: the number of agents N (e.g. reporters that arrived).
    Returns ``(B, R, E, d)``; weights sum to 1.
    """
    bt = torch.as_tensor(beta, dtype=own.dtype, device=own.device)
    nn = torch.as_tensor(n, dtype=own.dtype, device=own.device)
    if bt.ndim == 1:
        bt = bt[:, None, None, None]
    if nn.ndim == 1:
        nn = nn[:, None, None, None]
    b = clamp_beta(bt, nn)
    w_own = (1 + b) / nn.clamp_min(1)
    return w_own * own + (1 - w_own) * consensus


# ----------------------------------------------------------------------------- paper's beta


@dataclass(frozen=True)
class BetaConfig:
    """A hand-set two-point calibration of the paper's ``beta = f(rho, N)`` (see module docstring).

    Both points are required: there is no calibration that fits every scenario (rewards
    differ by scenario, team size and reward option). :class:`BetaCalibration` measures one."""

    rho_clean: float
    """rho = r_avg - pen_avg of an attack-free run (beta = 0 at or above it)."""
    rho_attacked: float
    """rho when half the swarm lies (beta = N/2 at or below it); must be < rho_clean."""
    integer: bool = True
    """Floor beta to an integer (needed for "median of N - beta agents")."""

    def __post_init__(self) -> None:
        check_number("BetaConfig.rho_clean", self.rho_clean)
        check_number("BetaConfig.rho_attacked", self.rho_attacked)
        if not self.rho_attacked < self.rho_clean:
            raise ValueError(
                f"BetaConfig.rho_attacked ({self.rho_attacked}) must be < BetaConfig.rho_clean ({self.rho_clean})"
            )
        if not isinstance(self.integer, bool):
            raise ValueError(f"BetaConfig.integer must be a bool, got {self.integer!r}")


@dataclass(frozen=True)
class BetaCalibration:
    """A measured calibration of ``beta = f(rho, N)``: the clean reference policy's rho curve per liar count.

    ``rho[k][t]`` is the mean over the calibration episodes of the running ``rho = r_avg - pen_avg``
    after step ``t + 1`` of an episode when ``k`` of the team's reporters lie (``k = 0 .. K``,
    ``K = floor(N/2)``); ``f`` inverts that curve at the step count (see
    :func:`calibrated_beta`). Made by :func:`agents.calibration.calibrate_reward_beta`
    from a finished clean run and stored with every run that uses it (``beta_calibration.json``).
    """

    rho: tuple[tuple[float, ...], ...]
    """``(K + 1, T)`` mean running rho after each step, for k = 0 .. K liars."""
    rho_std: tuple[float, ...] = ()
    """``(T,)`` std over the calibration episodes of the running rho with no liar (how noisy one env's rho is)."""
    integer: bool = False
    """Floor beta to an integer."""
    source: dict = field(default_factory=dict)
    """Where the calibration came from (clean run, attack, fusion, episodes, seed)."""

    def __post_init__(self) -> None:
        rho = tuple(tuple(float(v) for v in row) for row in self.rho)
        if len(rho) < 2 or not rho[0] or any(len(row) != len(rho[0]) for row in rho):
            raise ValueError(f"BetaCalibration.rho must be (K+1, T) with K >= 1, T >= 1; got row lengths {[len(r) for r in rho]}")
        if not all(math.isfinite(v) for row in rho for v in row):
            raise ValueError("BetaCalibration.rho must be finite")
        object.__setattr__(self, "rho", rho)
        std = tuple(float(v) for v in self.rho_std)
        if std and (len(std) != len(rho[0]) or not all(math.isfinite(v) and v >= 0 for v in std)):
            raise ValueError(f"BetaCalibration.rho_std must be empty or T={len(rho[0])} finite numbers >= 0")
        object.__setattr__(self, "rho_std", std)
        if not isinstance(self.integer, bool):
            raise ValueError(f"BetaCalibration.integer must be a bool, got {self.integer!r}")
        if not isinstance(self.source, dict):
            raise ValueError("BetaCalibration.source must be a dict")

    @property
    def max_beta(self) -> int:
        """K: the largest liar count calibrated."""
        return len(self.rho) - 1

    @property
    def steps(self) -> int:
        return len(self.rho[0])

    def to_dict(self) -> dict:
        return {"rho": [list(r) for r in self.rho], "rho_std": list(self.rho_std), "integer": self.integer,
                "source": self.source}

    @classmethod
    def from_dict(cls, data: dict) -> "BetaCalibration":
        check_config_kwargs(cls, data, "BetaCalibration")
        return cls(**data)


def paper_beta(rho: Tensor, n, cfg: BetaConfig) -> Tensor:
    """``f(rho, N)`` of Algorithm 1 line 13 with a two-point :class:`BetaConfig`: ``(B,)`` -> ``(B,)``."""
    n_t = torch.as_tensor(n, dtype=rho.dtype, device=rho.device)
    frac = (cfg.rho_clean - rho) / (cfg.rho_clean - cfg.rho_attacked)
    beta = (n_t / 2 * frac).clamp_min(0)
    beta = torch.minimum(beta, n_t / 2)
    return torch.floor(beta) if cfg.integer else beta


def calibrated_beta(rho: Tensor, step: Tensor, cal: BetaCalibration) -> Tensor:
    """``f(rho, N)`` from a measured :class:`BetaCalibration`: ``rho (B,)``, ``step (B,)`` (steps so far,
    >= 1; beyond T the last column is used) -> ``beta (B,)`` in ``[0, K]``.

    At step t the calibration's curve ``k -> rho_k(t)`` is made non-increasing (cumulative
    minimum over k) and inverted piecewise-linearly: ``rho >= rho_0(t)`` gives 0,
    ``rho <= rho_K(t)`` gives K, in between the liar count whose clean-policy rho it matches."""
    table = torch.tensor(cal.rho, dtype=torch.float64, device=rho.device).T  # (T, K+1)
    table = torch.cummin(table, dim=1).values
    t = (step.to(torch.int64).clamp(1, cal.steps) - 1).to(rho.device)
    col = table[t]  # (B, K+1)
    hi, lo = col[:, :-1], col[:, 1:]
    width = (hi - lo).clamp_min(1e-12)
    frac = ((hi - rho.to(torch.float64)[:, None]) / width).clamp(0.0, 1.0)
    frac = torch.where(hi - lo > 1e-12, frac, torch.zeros_like(frac))  # a flat segment adds nothing
    beta = frac.sum(-1)
    beta = torch.floor(beta) if cal.integer else beta
    return beta.to(rho.dtype)


class PaperBetaEstimator:
    """Lines 10-13 of Algorithm 1, per env: running averages of reward and penalty
    over the episode so far, ``rho = r_avg - pen_avg``, ``beta = f(rho, N)``.

    ``f`` is a measured :class:`BetaCalibration` (the clean reference policy's rho per liar
    count and step) or a hand-set two-point :class:`BetaConfig`. ``pool=True`` maps the mean rho
    of the B envs instead of each env's own: one episode's rho varies with its start far more
    than with the liars (N=5: std 0.36 per step against a gap of 0.85 between 0 and 1 liar of
    the paper's bias), and the B envs of a training batch all hold the same number of liars. ``update(reward (B, N),
    penalty (B, N) | None)`` after each env step; ``beta() -> (B,)``; ``reset(env_mask (B,) | None)``
    at episode starts. The penalty is the scenario's ``info["penalties"]`` (collisions among
    team-mates), never a reward event.
    """

    source = "reward"

    def __init__(self, n_envs: int, n_agents: int, cfg: BetaConfig | BetaCalibration, device="cpu", *, pool: bool = False):
        if not isinstance(pool, bool):
            raise ValueError(f"PaperBetaEstimator: pool must be a bool, got {pool!r}")
        self.pool = pool
        if n_envs < 1 or n_agents < 1:
            raise ValueError(f"PaperBetaEstimator: n_envs and n_agents must be >= 1, got {n_envs}, {n_agents}")
        if not isinstance(cfg, (BetaConfig, BetaCalibration)):
            raise ValueError(f"PaperBetaEstimator: cfg must be a BetaConfig or BetaCalibration, got {type(cfg).__name__}")
        if isinstance(cfg, BetaCalibration) and cfg.max_beta > n_agents // 2:
            raise ValueError(f"PaperBetaEstimator: calibration has K={cfg.max_beta} liars, more than N/2 for N={n_agents}")
        self.cfg = cfg
        self.n_agents = n_agents
        self.r_sum = torch.zeros(n_envs, dtype=torch.float64, device=device)
        self.p_sum = torch.zeros(n_envs, dtype=torch.float64, device=device)
        self.count = torch.zeros(n_envs, dtype=torch.float64, device=device)

    @property
    def calibration(self) -> BetaCalibration | None:
        return self.cfg if isinstance(self.cfg, BetaCalibration) else None

    def update(self, reward: Tensor, penalty: Tensor | None = None) -> None:
        """reward, penalty: ``(B, N)`` this step's per-agent reward and penalty (e.g. collisions)."""
        if reward.shape != (self.r_sum.shape[0], self.n_agents):
            raise ValueError(f"reward must be (B, N)={(self.r_sum.shape[0], self.n_agents)}, got {tuple(reward.shape)}")
        self.r_sum += reward.to(self.r_sum).mean(-1)
        if penalty is not None:
            if penalty.shape != reward.shape:
                raise ValueError(f"penalty must have reward's shape {tuple(reward.shape)}, got {tuple(penalty.shape)}")
            self.p_sum += penalty.to(self.p_sum).mean(-1)
        self.count += 1

    def rho(self) -> Tensor:
        """``(B,)`` r_avg - pen_avg (0 before the first update); with ``pool`` the mean over the envs
        at the same step count, for every env."""
        c = self.count.clamp_min(1)
        rho = self.r_sum / c - self.p_sum / c
        if not self.pool:
            return rho
        # pool envs that have taken the same number of steps (in the batched loop: all of them)
        same = self.count[:, None] == self.count[None, :]
        return (same.to(rho.dtype) @ rho) / same.sum(-1).to(rho.dtype)

    def beta(self) -> Tensor:
        """``(B,)`` estimated number of Byzantine agents (0 before the first update)."""
        if isinstance(self.cfg, BetaCalibration):
            b = calibrated_beta(self.rho(), self.count, self.cfg)
        else:
            b = paper_beta(self.rho(), self.n_agents, self.cfg)
        return torch.where(self.count > 0, b, torch.zeros_like(b))

    def reset(self, env_mask: Tensor | None = None) -> None:
        if env_mask is None:
            self.r_sum.zero_(), self.p_sum.zero_(), self.count.zero_()
            return
        m = env_mask.to(self.r_sum.device)
        for t in (self.r_sum, self.p_sum, self.count):
            t.masked_fill_(m, 0.0)


# ----------------------------------------------------------------------------- residual scoring


@dataclass(frozen=True)
class ResidualConfig:
    """Residual (Lemma 1) scoring of reporters."""

    sensor_noise: float = 0.0
    """Std sigma of honest reporters' per-coordinate Gaussian noise (world units)."""
    alpha: float = 0.4
    """Largest liar fraction assumed, in (0, 1/2); sets C_alpha."""
    quantile: float = 0.999
    """r is this quantile of the honest noise radius."""
    r_min: float = 1e-3
    """Floor on r (world units), so noiseless sensors do not flag rounding."""
    p_honest: float = 0.002
    """Assumed per-entity flag rate of an honest reporter (for the likelihood ratio)."""
    p_liar: float = 0.5
    """Assumed per-entity flag rate of a liar (for the likelihood ratio)."""
    alarm: float = 6.9
    """CUSUM level (nats) above which a reporter is a suspect (6.9 = log 1000)."""
    max_exclude_fraction: float = 0.49
    """At most floor(this * n_valid) reporters are excluded per env (keep < 1/2)."""
    drift: bool = True
    """Also run the drift test: a reporter whose residuals, summed over time per entity,
    stay offset from the other reporters' (a consistent small shift, e.g. ALIE) is a suspect."""
    drift_false_alarm: float = 1e-6
    """Per-reporter, per-step false-alarm probability of the drift test's chi-square threshold."""
    drift_min_steps: int = 3
    """Steps of evidence a reporter needs before the drift test may flag it."""
    min_reports: int = 3
    """An entity's reports are scored only when at least this many arrived: with two, the
    median cannot tell which one is wrong (partial sensing leaves many entities with 1-2 reports)."""

    def __post_init__(self) -> None:
        check_number("ResidualConfig.sensor_noise", self.sensor_noise, 0.0)
        check_number("ResidualConfig.alpha", self.alpha, 0.0, 0.5, low_open=True, high_open=True)
        check_number("ResidualConfig.quantile", self.quantile, 0.0, 1.0, low_open=True, high_open=True)
        check_number("ResidualConfig.r_min", self.r_min, 0.0, low_open=True)
        check_number("ResidualConfig.p_honest", self.p_honest, 0.0, 1.0, low_open=True, high_open=True)
        check_number("ResidualConfig.p_liar", self.p_liar, 0.0, 1.0, low_open=True, high_open=True)
        if not self.p_liar > self.p_honest:
            raise ValueError(f"ResidualConfig.p_liar ({self.p_liar}) must exceed p_honest ({self.p_honest})")
        check_number("ResidualConfig.alarm", self.alarm, 0.0, low_open=True)
        check_number("ResidualConfig.max_exclude_fraction", self.max_exclude_fraction, 0.0, 0.5, high_open=True)
        if not isinstance(self.drift, bool):
            raise ValueError(f"ResidualConfig.drift must be a bool, got {self.drift!r}")
        check_number("ResidualConfig.drift_false_alarm", self.drift_false_alarm, 0.0, 1.0, low_open=True, high_open=True)
        if isinstance(self.drift_min_steps, bool) or not isinstance(self.drift_min_steps, int) or self.drift_min_steps < 1:
            raise ValueError(f"ResidualConfig.drift_min_steps must be an int >= 1, got {self.drift_min_steps!r}")
        if isinstance(self.min_reports, bool) or not isinstance(self.min_reports, int) or self.min_reports < 1:
            raise ValueError(f"ResidualConfig.min_reports must be an int >= 1, got {self.min_reports!r}")

    def threshold(self, d: int) -> float:
        """``(1 + C_alpha) * max(r, r_min)`` for d-dimensional reports."""
        return lemma1_threshold(self.sensor_noise, d, alpha=self.alpha, quantile=self.quantile, r_min=self.r_min)


class ResidualScorer:
    """Per-env, per-reporter evidence against each reporter, from residuals to the median.

    Two tests, both accumulated over entities and time since the env's last reset:

    - *Lemma-1 CUSUM*: per (reporter, entity) a flag when the residual exceeds
      ``(1 + C_alpha) r``; ``llr (B, R)`` is the CUSUM of the Bernoulli log-likelihood
      ratio (flag rate ``p_liar`` vs ``p_honest``); alarm above ``alarm`` nats. The same
      CUSUM is also kept per (reporter, entity), ``llr_entity (B, R, E)``, so a liar that
      corrupts a single entity (its own position) is caught too.
    - *drift* (optional): per (reporter, entity) the mean residual vector over time,
      minus the coordinate-wise median of all reporters' means (removes the median's own
      error), scaled by ``sqrt(count) / sigma``; its squared norm summed over entities is
      chi-square with E*d degrees of freedom for an honest reporter with Gaussian noise
      ``sigma = max(sensor_noise, r_min)``.  ``drift_stat (B, R)``; alarm above the
      chi-square ``1 - drift_false_alarm`` quantile.  This catches small consistent shifts
      (ALIE-style) that never cross the per-entity threshold.

    State (sized on the first ``update``): ``llr``, ``flags``/``checks`` (cumulative counts
    of flagged / tested (reporter, entity) pairs), ``rsum (B, R, E, d)``, ``rcnt (B, R, E)``,
    ``steps (B, R)``.
    """

    def __init__(self, cfg: ResidualConfig | None = None):
        self.cfg = cfg or ResidualConfig()
        c = self.cfg
        self._a = math.log(c.p_liar / c.p_honest)  # per flagged entity
        self._b = math.log((1 - c.p_liar) / (1 - c.p_honest))  # per clean entity (< 0)
        self._zq = float(torch.special.ndtri(torch.tensor(1.0 - c.drift_false_alarm, dtype=torch.float64)))
        self.llr: Tensor | None = None
        self.llr_entity: Tensor | None = None
        self.flags: Tensor | None = None
        self.checks: Tensor | None = None
        self.rsum: Tensor | None = None
        self.rcnt: Tensor | None = None
        self.steps: Tensor | None = None
        self._drift_cache: tuple[Tensor, Tensor] | None = None

    def _ensure(self, B: int, R: int, E: int, d: int, device) -> None:
        if self.rsum is None or self.rsum.shape != (B, R, E, d) or self.rsum.device != torch.device(device):
            self.llr = torch.zeros(B, R, dtype=torch.float32, device=device)
            self.llr_entity = torch.zeros(B, R, E, dtype=torch.float32, device=device)
            self.flags = torch.zeros(B, R, dtype=torch.int64, device=device)
            self.checks = torch.zeros(B, R, dtype=torch.int64, device=device)
            self.rsum = torch.zeros(B, R, E, d, dtype=torch.float64, device=device)
            self.rcnt = torch.zeros(B, R, E, dtype=torch.float64, device=device)
            self.steps = torch.zeros(B, R, dtype=torch.int64, device=device)

    def update(self, reports: Tensor, median: Tensor, valid: Tensor) -> Tensor:
        """Score one step.

        Args:
            reports: ``(B, R, E, d)``.
            median: ``(B, E, d)`` the consensus the residuals are measured against.
            valid: ``(B, R, E)`` bool, which reports took part (arrived and finite); entities with
                fewer than ``min_reports`` valid reports are not scored.
        Returns:
            ``(B, R, E)`` bool flags of this step.
        """
        B, R, E, d = reports.shape
        self._ensure(B, R, E, d, reports.device)
        self._drift_cache = None
        if self.cfg.min_reports > 1:
            valid = valid & (valid.sum(1, keepdim=True) >= self.cfg.min_reports)
        thr = self.cfg.threshold(d)
        diff = reports - median[:, None]
        res = torch.linalg.vector_norm(diff, dim=-1)  # (B, R, E)
        flag = (res > thr) & valid
        nf = flag.sum(-1)
        nc = valid.sum(-1)
        step = self._a * nf.to(torch.float32) + self._b * (nc - nf).to(torch.float32)
        self.llr = (self.llr + step).clamp_min(0)
        # the same CUSUM per (reporter, entity): a liar corrupting one entity (e.g. its own
        # position) is drowned in the per-reporter sum by its honest entries
        fe = flag.to(torch.float32)
        step_e = self._a * fe + self._b * (valid.to(torch.float32) - fe)
        self.llr_entity = (self.llr_entity + step_e).clamp_min(0)
        self.flags += nf
        self.checks += nc
        if self.cfg.drift:
            # only residuals that passed the per-entity test feed the drift statistic (big
            # liars are already caught, and their huge residuals would swamp the sums)
            ok = valid & ~flag
            self.rsum += torch.where(ok[..., None], diff, 0.0).to(torch.float64)
            self.rcnt += ok.to(torch.float64)
            self.steps += (nc > 0).to(torch.int64)
        return flag

    def drift_stat(self) -> tuple[Tensor, Tensor]:
        """``(stat (B, R), threshold (B, R))`` of the drift test (see class doc); cached per update."""
        if self.rsum is None:
            raise RuntimeError("ResidualScorer.drift_stat: call update() first")
        if self._drift_cache is None:
            self._drift_cache = self._drift_stat()
        return self._drift_cache

    def _drift_stat(self) -> tuple[Tensor, Tensor]:
        B, R, E, d = self.rsum.shape
        sigma = max(self.cfg.sensor_noise, self.cfg.r_min)
        cnt = self.rcnt
        has = cnt > 0
        mean = self.rsum / cnt.clamp_min(1)[..., None]  # (B, R, E, d)
        # robust centre over reporters per (env, entity, coord)
        # robust centre over reporters per (env, entity, coord): median of those with evidence
        from .geomedian import _median_uniform

        valid = has.transpose(1, 2)[:, :, None, :].expand(B, E, d, R)
        nv = has.sum(1).clamp_min(1)[:, :, None].expand(B, E, d)
        centre = _median_uniform(mean.permute(0, 2, 3, 1), valid, nv)  # (B, E, d)
        dev = (mean - centre[:, None]) * (cnt.sqrt()[..., None] / sigma)
        stat = torch.where(has[..., None], dev.square(), 0.0).sum((-1, -2))  # (B, R)
        k = (has.sum(-1) * d).to(torch.float64).clamp_min(1)
        # Wilson-Hilferty chi-square quantile
        thr = k * (1 - 2 / (9 * k) + self._zq * torch.sqrt(2 / (9 * k))) ** 3
        return stat, thr

    def suspects(self) -> Tensor:
        """``(B, R)`` bool, True = an alarm of either test."""
        if self.llr is None:
            raise RuntimeError("ResidualScorer.suspects: call update() first")
        sus = (self.llr > self.cfg.alarm) | (self.llr_entity.amax(-1) > self.cfg.alarm)
        if self.cfg.drift:
            stat, thr = self.drift_stat()
            sus = sus | ((stat > thr) & (self.steps >= self.cfg.drift_min_steps))
        return sus

    def score(self) -> Tensor:
        """``(B, R)`` how suspicious (used to rank suspects): CUSUM nats + drift excess."""
        s = torch.maximum(self.llr, self.llr_entity.amax(-1)).to(torch.float64)
        if self.cfg.drift:
            stat, thr = self.drift_stat()
            s = s + (stat / thr - 1).clamp_min(0)
        return s

    def exclusion(self, arrived: Tensor) -> Tensor:
        """``(B, R)`` bool reporters to exclude: suspects, most suspicious first, at most
        ``floor(max_exclude_fraction * n_arrived)`` per env."""
        sus = self.suspects() & arrived
        cap = torch.floor(self.cfg.max_exclude_fraction * arrived.sum(-1).to(torch.float32)).to(torch.int64)
        score = torch.where(sus, self.score(), torch.full_like(self.llr, -1.0, dtype=torch.float64))
        order = torch.argsort(score, dim=-1, descending=True)
        rank = torch.empty_like(order)
        rank.scatter_(-1, order, torch.arange(score.shape[-1], device=score.device).expand_as(order).contiguous())
        return sus & (rank < cap[:, None])

    def reset(self, env_mask: Tensor | None = None) -> None:
        if self.llr is None:
            return
        self._drift_cache = None
        tensors = (self.llr, self.llr_entity, self.flags, self.checks, self.rsum, self.rcnt, self.steps)
        if env_mask is None:
            for t in tensors:
                t.zero_()
            return
        m = env_mask.to(self.llr.device)
        for t in tensors:
            t.masked_fill_(m.reshape(-1, *([1] * (t.ndim - 1))), 0)


class FlagBetaEstimator:
    """beta from the reporters' residual flags (beyond the paper): per env, the number of
    reporters the :class:`ResidualScorer` currently suspects (Lemma-1 CUSUM or drift alarm),
    at most ``floor(n_arrived / 2)``.

    The defense that owns it calls ``observe(reports (B, R, E, d), median (B, E, d) | None,
    valid (B, R, E))`` every step before reading ``beta()``; with ``median=None`` (a defense
    whose consensus is not the geometric median, e.g. ``mean_su``) the estimator takes the
    geometric median of the valid reports itself. Unlike the paper's reward estimate it needs
    no calibration run and answers *who*, not only how many: ``suspects() (B, R)``.
    ``reset(env_mask)`` at episode starts clears the evidence.
    """

    source = "flags"

    def __init__(self, cfg: ResidualConfig | None = None, **residual) -> None:
        if cfg is not None and residual:
            raise ValueError("FlagBetaEstimator: give a ResidualConfig or its fields, not both")
        check_config_kwargs(ResidualConfig, residual, "FlagBetaEstimator")
        self.cfg = cfg or ResidualConfig(**residual)
        self.scorer = ResidualScorer(self.cfg)
        self._beta: Tensor | None = None
        self._suspects: Tensor | None = None

    def observe(self, reports: Tensor, median: Tensor | None, valid: Tensor) -> None:
        if median is None:
            from .geomedian import geometric_median

            v = valid.transpose(1, 2)  # (B, E, R)
            usable = v.any(-1)
            v = v | ~usable[..., None]
            median = geometric_median(reports.transpose(1, 2), mask=None if bool(v.all()) else v)
        else:
            usable = valid.any(1)
        self.scorer.update(reports, median, valid & usable[:, None, :])
        arrived = valid.any(-1)  # (B, R)
        sus = self.scorer.exclusion(arrived)  # suspects, most suspicious first, fewer than half
        self._suspects = sus
        cap = torch.div(arrived.sum(-1), 2, rounding_mode="floor")
        self._beta = torch.minimum(sus.sum(-1), cap).to(torch.float32)

    def beta(self) -> Tensor | float:
        """``(B,)`` suspects per env (0.0 before the first ``observe``)."""
        return 0.0 if self._beta is None else self._beta

    def suspects(self) -> Tensor:
        """``(B, R)`` bool: the reporters counted in beta."""
        if self._suspects is None:
            raise RuntimeError("FlagBetaEstimator.suspects: no step observed yet")
        return self._suspects.clone()

    def reset(self, env_mask: Tensor | None = None) -> None:
        self.scorer.reset(env_mask)
        if self._beta is None:
            return
        if env_mask is None:
            self._beta.zero_()
            self._suspects.zero_()
        else:
            m = env_mask.to(self._beta.device)
            self._beta.masked_fill_(m, 0.0)
            self._suspects.masked_fill_(m[:, None], False)
