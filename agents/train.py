"""Training runs: ``train(cfg) -> run folder``.

One run = one learner on one batched scenario under one attack/defense
setting and one seed.  The run folder (``<out_dir>/<run_name>/``) holds:

- ``config.json``      the resolved :class:`TrainConfig` plus the learner's full hyper-parameters;
- ``metrics.csv``      one row per batch of B episodes (columns below);
- ``tb/``              TensorBoard events (``tensorboard=None``, the default: when the ``tensorboard``
                       package is installed; True: required; False: never);
- ``checkpoints/``     ``policy_ep<k>.pt`` every ``checkpoint_every`` episodes and ``policy.pt`` (final),
                       in the format of :mod:`agents.checkpoint`;
- ``learning_curve.png`` mean episode reward against episodes;
- ``summary.json``     headline figures (mean reward over training, over the last 10 %, env steps/s, ...).

``metrics.csv`` columns: ``episode`` (episodes finished so far, counting each
of the B envs), ``env_steps`` (agent-team steps so far), ``reward`` (mean over
the B episodes of the team's mean per-agent return, mpe2 reward conventions),
``reward_std`` (std over the B episodes), ``collisions`` (mean per agent per
episode), ``wall_s``, then the latest learner losses (``loss/...``) and, with a
state-update defense, ``consensus/beta`` (mean beta over the batch's steps); with a
defense that names suspects (``geomed_su_excl``, ``beta="flags"``), ``detect/tpr`` and
``detect/fpr`` (fraction of liars / honest reporters suspected at the last step).

The team whose reward is reported is every agent for cooperative navigation
and the predators (``adversary_*``) for predator-prey.

Dynamics: ``dynamics="multirotor"`` trains in the multirotor world of
:func:`sim.make_env` (velocity setpoints in m/s tracked by
:func:`sim.physics.velocity_loop`, parameters ``dynamics_params`` =
:class:`sim.physics.MultirotorConfig` fields); ``actions="auto"`` then means continuous
setpoints for ddpg / maddpg / resilient and the 5 discrete setpoint directions for a2c,
and ``max_cycles`` defaults to :data:`MULTIROTOR_MAX_CYCLES`. The resolved values are
recorded in ``config.json`` and in the checkpoint (``dynamics``, ``actions``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from agents.checkpoint import save_checkpoint
from agents.learners import ALGOS, config_class, make_learner
from agents.learners.common import config_from_dict

SCENARIOS = ("cooperative_navigation", "predator_prey")
ATTACKS = ("none", "bias", "replacement", "colluding", "stealthy", "on_off", "self_position")
DYNAMICS = ("mpe", "multirotor")
ACTIONS = ("auto", "discrete", "continuous")
MPE_MAX_CYCLES = 25
"""Episode length with mpe dynamics (mpe2's default, 2.5 s at 0.1 s per step)."""
MULTIROTOR_MAX_CYCLES = 60
"""Default episode length with multirotor dynamics: 6 s at 10 Hz. Flying straight to its landmark at
the default limits (5 m/s, 2.5 m/s^2) from the scenario's random starts, 99 % of vehicles arrive
within 5.4 s (median 3.1 s; corner to corner of the 20 m x 20 m arena, 28 m, takes 6.7 s;
``python bench/episode_length.py``); mpe2's 25 steps (2.5 s) would end most episodes in mid-flight.
The time limit is not terminal (learners bootstrap through it), so policies learn to keep
station at the landmarks beyond it."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Unknown keys and bad values are errors naming the field."""

    scenario: str = "cooperative_navigation"
    """Batched scenario name passed to ``sim.make_env`` (cooperative_navigation, predator_prey)."""
    algo: str = "maddpg"
    """Learner: a2c, ddpg, maddpg or resilient (Algorithm 1)."""
    defense: str = "none"
    """Fusion of peer reports, a name for ``agents.consensus.make_defense``; "none" = the env's mean fusion.
    The resilient learner defaults to the paper's defense when left at "none"."""
    defense_params: dict = field(default_factory=dict)
    """Extra keyword arguments for ``make_defense``."""
    attack: str = "none"
    """Attack model of the liars' reports (none, bias, replacement, colluding, stealthy, on_off, self_position)."""
    attack_params: dict = field(default_factory=dict)
    """Fields of the attack model (e.g. mu/sigma for bias; low/high for replacement); defaults are sim's."""
    malicious: int = 0
    """Number of liars in the reporting team (all agents for coop-nav, the predators for predator-prey)."""
    agents: int = 3
    """N: agents in cooperative navigation; predators in predator-prey."""
    scenario_params: dict = field(default_factory=dict)
    """Extra keyword arguments for the scenario (e.g. n_prey, n_obstacles)."""
    episodes: int = 5000
    """Training episodes in total (summed over the B parallel envs)."""
    n_envs: int = 32
    """B: environments stepped together."""
    max_cycles: int | None = None
    """Episode length in steps; None = 25 (mpe, the paper's) or ``MULTIROTOR_MAX_CYCLES`` (multirotor)."""
    seed: int = 0
    """Seeds the env's and the learner's generators."""
    algo_params: dict = field(default_factory=dict)
    """Overrides of the learner's hyper-parameters (see each learner's Config)."""
    sensor_noise: float = 0.0
    """Std of the agents' perception noise (world units)."""
    sensing_radius: float | None = None
    """Partial sensing: an agent perceives entities only within this distance (world units); None = everywhere."""
    sensing_dropout: float = 0.0
    """Partial sensing: probability that an agent misses an entity at a step, in [0, 1)."""
    device: str = "cpu"
    """Torch device for env and networks."""
    out_dir: str = "runs"
    """Parent folder of the run folder."""
    run_name: str | None = None
    """Run folder name; default ``{scenario}__{algo}__{defense}__{attack}{malicious}__N{agents}__s{seed}__{time}``."""
    checkpoint_every: int = 1000
    """Save a checkpoint every this many episodes (0 = final only)."""
    log_every: int = 1
    """Write a metrics row every this many episode batches."""
    progress: bool = True
    """Show a rich progress bar."""
    tensorboard: bool | None = None
    """Also write TensorBoard events to ``tb/``: None = when the optional ``tensorboard`` package
    is installed, True = required (an error if it is missing), False = never."""
    dynamics: str = "mpe"
    """World the agents fly in: "mpe" (mpe2's point masses, forces as actions) or "multirotor"
    (velocity setpoints in m/s tracked by a flight controller's velocity loop)."""
    dynamics_params: dict = field(default_factory=dict)
    """Multirotor only: fields of ``sim.physics.MultirotorConfig`` (tau_s, max_accel_m_s2, max_speed_m_s,
    control_dt_s, world_scale_m); resolved to all of them (defaults filled in)."""
    actions: str = "auto"
    """"discrete", "continuous" (multirotor velocity setpoints; ddpg/maddpg/resilient) or "auto":
    continuous for the DDPG family in multirotor dynamics, discrete otherwise. Resolved."""

    def __post_init__(self) -> None:
        _resolve_dynamics(self)
        if self.scenario not in SCENARIOS:
            raise ValueError(f"TrainConfig.scenario must be one of {list(SCENARIOS)}, got {self.scenario!r}")
        if self.algo not in ALGOS:
            raise ValueError(f"TrainConfig.algo must be one of {list(ALGOS)}, got {self.algo!r}")
        if self.attack not in ATTACKS:
            raise ValueError(f"TrainConfig.attack must be one of {list(ATTACKS)}, got {self.attack!r}")
        for name in ("agents", "episodes", "n_envs", "max_cycles", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("malicious", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.malicious > self.agents:
            raise ValueError(f"TrainConfig.malicious ({self.malicious}) cannot exceed agents ({self.agents})")
        if self.attack != "none" and self.malicious == 0:
            raise ValueError(f"TrainConfig.attack={self.attack!r} needs malicious >= 1")
        if self.attack == "none" and self.malicious > 0:
            raise ValueError("TrainConfig.malicious > 0 needs an attack (e.g. attack='bias')")
        if not (self.sensor_noise >= 0 and math.isfinite(self.sensor_noise)):
            raise ValueError(f"TrainConfig.sensor_noise must be a finite number >= 0, got {self.sensor_noise}")
        try:
            self.sensing()
        except ValueError as exc:
            raise ValueError(f"TrainConfig.sensing_radius / sensing_dropout: {exc}") from None
        for name in ("algo_params", "attack_params", "defense_params", "scenario_params"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"TrainConfig.{name} must be a dict, got {type(getattr(self, name)).__name__}")
        _check_scenario_params(self)
        # validate learner hyper-parameters now, not after the env is built
        config_from_dict(config_class(self.algo), self.algo_params, what=f"TrainConfig.algo_params ({self.algo})")
        if self.algo == "resilient" and self.defense == "none":
            object.__setattr__(self, "defense", RESILIENT_DEFAULT_DEFENSE)
        from agents.consensus import DEFENSES

        if self.defense != "none" and self.defense not in DEFENSES:
            raise ValueError(f"TrainConfig.defense must be 'none' or one of {sorted(DEFENSES)}, got {self.defense!r}")

    def sensing(self):
        """The run's :class:`sim.comm.SensingConfig`, or None with full sensing."""
        if self.sensing_radius is None and self.sensing_dropout == 0:
            return None
        from sim.comm import SensingConfig

        return SensingConfig(radius=self.sensing_radius, dropout=self.sensing_dropout)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        return config_from_dict(cls, values, what="TrainConfig")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def default_run_name(self) -> str:
        att = "clean" if self.attack == "none" else f"{self.attack}{self.malicious}"
        dyn = "" if self.dynamics == "mpe" else f"{self.dynamics}__"
        return f"{self.scenario}__{dyn}{self.algo}__{self.defense}__{att}__N{self.agents}__s{self.seed}__{time.strftime('%Y%m%d-%H%M%S')}"

    def multirotor(self):
        """The run's ``sim.physics.MultirotorConfig`` (None with mpe dynamics)."""
        if self.dynamics != "multirotor":
            return None
        from sim.physics import MultirotorConfig

        return MultirotorConfig.from_dict(self.dynamics_params)

    def action_space(self):
        """The learners' ``ActionSpace``: mpe2's discrete 5, or continuous setpoints bounded by max_speed_m_s."""
        from agents.learners import DISCRETE5, ActionSpace

        if self.actions == "continuous":
            return ActionSpace(kind="continuous", dim=2, high=self.multirotor().max_speed_m_s)
        return DISCRETE5


def _resolve_dynamics(cfg: "TrainConfig") -> None:
    """Validate ``dynamics`` / ``dynamics_params`` / ``actions`` and fill in their resolved values
    (and ``max_cycles``'s default) before anything is built."""
    from agents.learners import supports_continuous

    if cfg.dynamics not in DYNAMICS:
        raise ValueError(f"TrainConfig.dynamics must be one of {list(DYNAMICS)}, got {cfg.dynamics!r}")
    if not isinstance(cfg.dynamics_params, dict):
        raise ValueError(f"TrainConfig.dynamics_params must be a dict, got {type(cfg.dynamics_params).__name__}")
    if cfg.actions not in ACTIONS:
        raise ValueError(f"TrainConfig.actions must be one of {list(ACTIONS)}, got {cfg.actions!r}")
    if cfg.algo not in ALGOS:
        raise ValueError(f"TrainConfig.algo must be one of {list(ALGOS)}, got {cfg.algo!r}")
    if cfg.dynamics == "mpe":
        if cfg.dynamics_params:
            raise ValueError(f"TrainConfig.dynamics_params {sorted(cfg.dynamics_params)} need dynamics='multirotor'")
        if cfg.actions == "continuous":
            raise ValueError("TrainConfig.actions='continuous' needs dynamics='multirotor' (the learners act on mpe2's "
                             "discrete actions)")
        actions = "discrete"
    else:
        from sim.physics import MultirotorConfig

        try:
            params = MultirotorConfig.from_dict(cfg.dynamics_params).to_dict()
        except (TypeError, ValueError) as exc:
            raise ValueError(f"TrainConfig.dynamics_params: {exc}") from None
        object.__setattr__(cfg, "dynamics_params", params)
        actions = cfg.actions
        if actions == "auto":
            actions = "continuous" if supports_continuous(cfg.algo) else "discrete"
        if actions == "continuous" and not supports_continuous(cfg.algo):
            raise ValueError(f"TrainConfig.actions='continuous': {cfg.algo} supports discrete actions only "
                             "(use actions='discrete' or a DDPG-family learner)")
    object.__setattr__(cfg, "actions", actions)
    if cfg.max_cycles is None:
        object.__setattr__(cfg, "max_cycles", MPE_MAX_CYCLES if cfg.dynamics == "mpe" else MULTIROTOR_MAX_CYCLES)
    if isinstance(cfg.max_cycles, bool) or not isinstance(cfg.max_cycles, int):
        raise ValueError(f"TrainConfig.max_cycles must be an int >= 1, got {cfg.max_cycles!r}")


def _scenario_size_field(scenario: str) -> str:
    """The scenario argument ``TrainConfig.agents`` sets: coop-nav's N, predator-prey's predators."""
    return "n_agents" if scenario == "cooperative_navigation" else "num_adversaries"


def _scenario_kwargs(cfg: "TrainConfig") -> dict[str, Any]:
    """The scenario arguments of ``cfg`` for ``sim.make_env``: its ``scenario_params`` plus the team size."""
    return {**cfg.scenario_params, _scenario_size_field(cfg.scenario): cfg.agents}


def _check_scenario_params(cfg: "TrainConfig") -> None:
    """``scenario_params`` must be arguments of the scenario's config (other than the team size,
    which ``agents`` sets) with valid values; checked before any env is built."""
    from sim.scenarios import SCENARIOS as SCENARIO_CLASSES

    cfg_cls = SCENARIO_CLASSES[cfg.scenario][1]
    size = _scenario_size_field(cfg.scenario)
    known = sorted(set(cfg_cls.__dataclass_fields__) - {size})
    unknown = sorted(set(cfg.scenario_params) - set(known))
    if unknown:
        hint = f" ({size} is set by TrainConfig.agents)" if size in unknown else ""
        raise ValueError(f"TrainConfig.scenario_params: unknown field(s) {unknown} for {cfg.scenario}{hint}; valid fields: {known}")
    try:
        cfg_cls(**_scenario_kwargs(cfg))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"TrainConfig.scenario_params: {exc}") from None


RESILIENT_DEFAULT_DEFENSE = "geomed_su"
"""The paper's defense (geometric median + state update); used by ``algo=resilient`` unless set."""
RESILIENT_DEFAULT_BETA = "flags"
"""The resilient learner's beta estimate unless ``defense_params`` sets ``beta``: the reporters'
residual flags (:class:`agents.consensus.FlagBetaEstimator`). ``beta="reward"`` is the paper's
reward-based estimate (calibrated from a clean run, see :mod:`agents.calibration`)."""


# --- building the pieces ------------------------------------------------------------------------
def build_attack(cfg: TrainConfig, team_size: int):
    """The ``sim.attacks.AttackConfig`` of ``cfg`` (None without an attack).

    Liars are ``cfg.malicious`` of the ``team_size`` reporters, drawn per env at each reset.
    """
    if cfg.attack == "none":
        return None
    from sim.attacks import AttackConfig, attack_from_dict

    frac = cfg.malicious / team_size
    try:
        model = attack_from_dict({"model": cfg.attack, **cfg.attack_params, "fraction": frac}, where="attack").model
    except ValueError as exc:
        raise ValueError(f"TrainConfig.attack_params: {exc}") from None
    return AttackConfig(model=model, fraction=frac)


#: defenses that score reporters' residuals and so need the sensor noise (``ResidualConfig.sensor_noise``)
_RESIDUAL_DEFENSES = ("geomed_su_excl",)


def defense_params(cfg: TrainConfig) -> dict[str, Any]:
    """``cfg.defense_params`` completed with what the run knows: the sensor noise for residual
    scoring (``geomed_su_excl``, ``beta="flags"``) unless given, and the resilient learner's
    default beta estimate (``"flags"``) for its state-update defenses."""
    params = dict(cfg.defense_params)
    if cfg.algo == "resilient" and cfg.defense in ("geomed_su", "mean_su") and "beta" not in params:
        params["beta"] = RESILIENT_DEFAULT_BETA
    if (cfg.defense in _RESIDUAL_DEFENSES or params.get("beta") == "flags") and "sensor_noise" not in params:
        params["sensor_noise"] = cfg.sensor_noise
    return params


def build_defense(cfg: TrainConfig, team_size: int, *, run: Path | None = None):
    """``(fusion, reward_beta_estimator | None)`` for ``cfg.defense``; fusion None = the env's default
    mean fusion. ``run``: the run folder a reward-beta calibration is stored in."""
    if cfg.defense == "none":
        return None, None
    params = defense_params(cfg)
    if params.get("beta") == "reward":
        from agents.learners.resilient import make_resilient_defense

        if cfg.algo != "resilient":
            raise ValueError("TrainConfig.defense_params: beta='reward' needs algo='resilient' (it feeds the rewards)")
        return make_resilient_defense(cfg, params, team_size, run=run)
    from agents.consensus import make_defense

    try:
        return make_defense(cfg.defense, **params), None
    except ValueError as exc:
        raise ValueError(f"TrainConfig.defense_params: {exc}") from None


def build_env(cfg: TrainConfig, generator: torch.Generator, *, n_envs: int | None = None, fusion=None, attack=None):
    """``sim.make_env`` for ``cfg``; returns ``(env, team_index (T,) long)``."""
    import sim

    env = sim.make_env(
        cfg.scenario,
        n_envs=n_envs or cfg.n_envs,
        max_cycles=cfg.max_cycles,
        continuous_actions=cfg.actions == "continuous",
        dynamics=cfg.dynamics,
        multirotor=cfg.multirotor(),
        attack=attack,
        fusion=fusion,
        sensor_noise=cfg.sensor_noise,
        sensing=cfg.sensing(),
        generator=generator,
        device=cfg.device,
        **_scenario_kwargs(cfg),  # cfg.agents: coop-nav's n_agents, predator-prey's num_adversaries
    )
    return env, team_index(env)


def team_index(env) -> Tensor:
    """Indices of the agents whose reward is reported: predators in predator-prey, else everyone."""
    names = list(env.agent_names)
    adv = [i for i, n in enumerate(names) if n.startswith("adversary")]
    idx = adv if adv and len(adv) < len(names) else list(range(len(names)))
    return torch.tensor(idx, dtype=torch.long)


def team_size(cfg: TrainConfig) -> int:
    return cfg.agents


# --- the loop -----------------------------------------------------------------------------------
def train(cfg: TrainConfig | dict, *, env=None) -> Path:
    """Train ``cfg.algo`` on ``cfg.scenario``; returns the run folder.

    ``env`` may be passed pre-built (it must match ``cfg``); by default it is
    built with :func:`build_env`.
    """
    if isinstance(cfg, dict):
        cfg = TrainConfig.from_dict(cfg)
    run = Path(cfg.out_dir) / (cfg.run_name or cfg.default_run_name())
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)

    env_gen = torch.Generator().manual_seed(cfg.seed)
    learn_gen = torch.Generator().manual_seed(cfg.seed + 1_000_003)
    defense, estimator = build_defense(cfg, team_size(cfg), run=run)
    if env is None:
        env, team = build_env(cfg, env_gen, fusion=defense, attack=build_attack(cfg, team_size(cfg)))
    else:
        team = team_index(env)
    B, N = env.n_envs, env.n_agents
    learner = make_learner(cfg.algo, N, env.obs_dim, cfg.algo_params, n_envs=B, generator=learn_gen, device=cfg.device,
                           actions=cfg.action_space())
    after_step = getattr(learner, "after_step", None)
    if hasattr(learner, "attach_defense"):
        learner.attach_defense(defense, estimator)

    resolved = {"train": cfg.to_dict(), "algo_config": dataclasses.asdict(learner.cfg),
                "env": {"obs_dim": env.obs_dim, "n_agents": N, "agent_names": list(env.agent_names), "team": team.tolist()}}
    (run / "config.json").write_text(json.dumps(resolved, indent=2, default=str))

    tb = None if (cfg.tensorboard is not None and not cfg.tensorboard) else _tensorboard(run, required=bool(cfg.tensorboard))
    n_batches = math.ceil(cfg.episodes / B)
    rows: list[dict[str, Any]] = []
    metrics_f = open(run / "metrics.csv", "w", newline="")
    writer: csv.DictWriter | None = None
    logs: dict[str, float] = {}
    t0 = time.perf_counter()
    env_steps = 0
    next_ckpt = cfg.checkpoint_every or None
    progress = _progress(cfg.progress)
    meta = _ckpt_meta(cfg, env, learner)
    probe = DefenseProbe(defense, team)
    ck_kw = {"actions": learner.actions, "dynamics": cfg.multirotor()}
    interrupted = False
    try:
        with progress:
            task = progress.add_task(f"{cfg.algo} {cfg.scenario} N={N}", total=n_batches * B, reward=float("nan"), sps=0.0)
            obs = env.reset(seed=cfg.seed)
            for k in range(n_batches):
                ep_ret = torch.zeros(B, N, device=env.device)
                ep_col = torch.zeros(B, N, device=env.device)
                for _t in range(env.max_cycles):
                    actions = learner.act(obs, explore=True)
                    next_obs, reward, done, info = env.step(actions)
                    step_logs = learner.observe(obs, actions, reward, next_obs, done, info.get("terminated"))
                    if step_logs:
                        logs.update(step_logs)
                    ep_ret += reward
                    col = info["collisions"].float() if "collisions" in info else torch.zeros_like(reward)
                    ep_col += col
                    if after_step is not None:
                        after_step(reward[:, team], penalties(info, reward)[:, team])
                    probe.step()
                    obs = next_obs
                    env_steps += B
                    if bool(done.all()):
                        break
                ep_logs = learner.end_episode(ep_ret[:, team], {"episode_penalties": ep_col[:, team], **info})
                logs.update(ep_logs)
                logs.update(probe.end_episode(info["malicious"]))
                obs = env.reset()
                episodes_done = (k + 1) * B
                team_ret = ep_ret[:, team].mean(-1)  # (B,)
                wall = time.perf_counter() - t0
                row = {
                    "episode": episodes_done,
                    "env_steps": env_steps,
                    "reward": float(team_ret.mean()),
                    "reward_std": float(team_ret.std()) if B > 1 else 0.0,
                    "collisions": float(ep_col[:, team].mean()),
                    "wall_s": round(wall, 3),
                    **{key: logs.get(key, float("nan")) for key in _log_keys(learner) + probe.keys},
                }
                rows.append(row)
                if k % cfg.log_every == 0 or k == n_batches - 1:
                    if writer is None:
                        writer = csv.DictWriter(metrics_f, fieldnames=list(row))
                        writer.writeheader()
                    writer.writerow(row)
                    metrics_f.flush()
                    if tb is not None:
                        tb.add_scalar("reward/episode", row["reward"], episodes_done)
                        tb.add_scalar("collisions/episode", row["collisions"], episodes_done)
                        tb.add_scalar("perf/env_steps_per_s", env_steps / max(wall, 1e-9), episodes_done)
                        for key, v in logs.items():
                            tb.add_scalar(key, v, episodes_done)
                if next_ckpt is not None and episodes_done >= next_ckpt:
                    save_checkpoint(run / "checkpoints" / f"policy_ep{episodes_done}.pt", learner, meta, **ck_kw)
                    while next_ckpt <= episodes_done:
                        next_ckpt += cfg.checkpoint_every
                progress.update(task, completed=episodes_done, reward=row["reward"], sps=env_steps / max(wall, 1e-9))
    except KeyboardInterrupt:  # Ctrl-C / SIGTERM (sim.interrupt): keep the finished episode batches
        interrupted = True
    finally:
        metrics_f.close()
        if tb is not None:
            tb.close()
    save_checkpoint(run / "checkpoints" / "policy.pt", learner, meta, **ck_kw)
    wall = time.perf_counter() - t0
    summary = summarize(rows)
    summary.update({"wall_s": round(wall, 2), "env_steps": env_steps, "env_steps_per_s": round(env_steps / max(wall, 1e-9), 1),
                    "updates": learner.n_updates, "skipped_updates": learner.skipped_updates,
                    "buffer_dropped": getattr(getattr(learner, "buffer", None), "dropped", 0),
                    "episodes_planned": n_batches * B, "interrupted": interrupted})
    (run / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_curve(rows, run / "learning_curve.png", title=run.name)
    if interrupted:
        from sim.interrupt import Interrupted

        done = rows[-1]["episode"] if rows else 0
        raise Interrupted(kept=[f"{run} ({done} of {n_batches * B} episodes: checkpoints/policy.pt, metrics.csv, "
                                f"summary.json marked interrupted)"], result=run)
    return run


def summarize(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Mean reward over all training episodes and over the last 10 %."""
    if not rows:
        return {"episodes": 0}
    r = torch.tensor([row["reward"] for row in rows], dtype=torch.float64)
    tail = r[-max(1, len(r) // 10):]
    return {"episodes": rows[-1]["episode"], "reward_mean": float(r.mean()), "reward_last10pct": float(tail.mean()),
            "reward_first": float(r[0]), "reward_max": float(r.max())}


def _log_keys(learner) -> list[str]:
    return {"a2c": ["loss/policy", "loss/value", "loss/entropy"]}.get(learner.algo, ["loss/critic", "loss/actor", "q/mean"])


def penalties(info: dict, reward: Tensor) -> Tensor:
    """``(B, N)`` this step's penalties for the paper's ``rho = r_avg - pen_avg``: the scenario's
    ``info["penalties"]`` (collisions among team-mates; never captures), zeros if it has none."""
    pen = info.get("penalties")
    return pen.to(reward.dtype) if pen is not None else torch.zeros_like(reward)


class DefenseProbe:
    """What a defense says about the liars, per batch of episodes: the mean of its beta over the
    steps (``consensus/beta``, state-update defenses) and, at each episode's last step, the
    fraction of liars and of honest reporters it suspects (``detect/tpr``, ``detect/fpr``; NaN
    where there are none). ``team (T,)``: the reporters' agent indices."""

    def __init__(self, defense, team: Tensor) -> None:
        self.defense = defense
        self.team = team
        self._beta_fn = getattr(defense, "current_beta", None)
        sus = getattr(defense, "suspects", None)
        est = getattr(defense, "estimator", None)
        self._suspects_fn = sus if sus is not None and (est is None or hasattr(est, "suspects")) else None
        self.keys = ([] if self._beta_fn is None else ["consensus/beta"]) + \
                    ([] if self._suspects_fn is None else ["detect/tpr", "detect/fpr"])
        self._beta_sum = 0.0
        self._beta_n = 0

    def step(self) -> None:
        if self._beta_fn is None:
            return
        b = self._beta_fn()
        self._beta_sum += float(b.float().mean()) if isinstance(b, Tensor) else float(b)
        self._beta_n += 1

    def end_episode(self, malicious: Tensor) -> dict[str, float]:
        out: dict[str, float] = {}
        if self._beta_n:
            out["consensus/beta"] = self._beta_sum / self._beta_n
            self._beta_sum, self._beta_n = 0.0, 0
        if self._suspects_fn is not None:
            try:
                sus = self._suspects_fn()
            except RuntimeError:  # the fusion never ran (no communication in this env)
                return out
            out.update(detection(sus, malicious[:, self.team.to(malicious.device)]))
        return out


def detection(suspects: Tensor, liars: Tensor) -> dict[str, float]:
    """``suspects``, ``liars`` ``(B, R)`` bool -> ``{"detect/tpr", "detect/fpr"}`` (NaN without liars / honest)."""
    liars = liars.to(suspects.device)
    n_l, n_h = int(liars.sum()), int((~liars).sum())
    return {"detect/tpr": float((suspects & liars).sum()) / n_l if n_l else float("nan"),
            "detect/fpr": float((suspects & ~liars).sum()) / n_h if n_h else float("nan")}


def _ckpt_meta(cfg: TrainConfig, env, learner) -> dict[str, Any]:
    return {"algo": cfg.algo, "scenario": cfg.scenario, "defense": cfg.defense, "attack": cfg.attack,
            "malicious": cfg.malicious, "seed": cfg.seed, "agent_names": list(env.agent_names),
            "obs_dims": list(getattr(env, "obs_dims", [env.obs_dim] * env.n_agents)), "max_cycles": cfg.max_cycles,
            "dynamics": cfg.dynamics, "scenario_params": dict(cfg.scenario_params), "sensor_noise": cfg.sensor_noise,
            "train_config": cfg.to_dict()}


def tensorboard_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


def _tensorboard(run: Path, *, required: bool):
    hint = "TrainConfig.tensorboard=True needs the tensorboard package: pip install 'swarmguard[tensorboard]'"
    if not tensorboard_available():
        if required:
            raise RuntimeError(hint)
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:  # installed but broken: only an error when asked for
        if required:
            raise RuntimeError(f"{hint} ({exc})") from exc
        import warnings

        warnings.warn(f"tensorboard is installed but cannot be imported ({exc}); no tb/ events", RuntimeWarning, stacklevel=2)
        return None
    return SummaryWriter(str(run / "tb"))


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False

    def add_task(self, *a, **k):
        return 0

    def update(self, *a, **k):
        pass


def _progress(enabled: bool):
    if not enabled:
        return _NoProgress()
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = Console(stderr=True)
    if not console.is_terminal:  # no bar frames into a pipe or a log file: the summary at the end says it all
        return _NoProgress()
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes  reward {task.fields[reward]:8.2f}  {task.fields[sps]:7.0f} steps/s"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    )


def plot_curve(rows: list[dict[str, Any]], path: Path, *, title: str = "") -> None:
    """Learning curve PNG: mean episode reward (± std over the B envs) against episodes."""
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["episode"] for r in rows]
    y = torch.tensor([r["reward"] for r in rows])
    s = torch.tensor([r["reward_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.plot(x, y, lw=1.2)
    ax.fill_between(x, y - s, y + s, alpha=0.2)
    ax.set_xlabel("episode")
    ax.set_ylabel("mean episode reward (per agent)")
    ax.set_title(title, fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --- evaluation ---------------------------------------------------------------------------------
REFERENCES = ("random", "hover", "scripted_greedy", "scripted_index", "scripted_nearest")
"""Reference policies :func:`evaluate` can play beside the trained one on the same episodes:
uniform random actions, hover (no-op / zero setpoint), and (multirotor cooperative navigation)
the scripted go-to-landmark policies of :class:`agents.policies.GoToLandmarkPolicy`."""


def load_run_config(run: str | Path) -> TrainConfig:
    """The TrainConfig stored in a run folder's ``config.json`` (or, for a checkpoint file or a
    shipped policy's name, in the checkpoint's ``meta.train_config``)."""
    path = Path(run) / "config.json"
    if path.is_file():
        return TrainConfig.from_dict(json.loads(path.read_text())["train"])
    if Path(run).is_dir():
        raise ValueError(f"{run}: not a run folder (no config.json)")
    from agents.checkpoint import CheckpointError, read_checkpoint

    try:
        ck = read_checkpoint(run)
    except CheckpointError as exc:
        raise ValueError(f"{run}: not a run folder, checkpoint or shipped policy ({exc})") from None
    tc = ck.get("meta", {}).get("train_config")
    if not isinstance(tc, dict):
        raise ValueError(f"{run}: the checkpoint records no train_config")
    return TrainConfig.from_dict(tc)


def reference_policy(name: str, cfg: TrainConfig, n_agents: int, seed: int):
    """The ``act`` of reference ``name`` (one of :data:`REFERENCES`) for runs of ``cfg``."""
    from agents.policies import GoToLandmarkPolicy, HoverPolicy, RandomPolicy

    cont = cfg.actions == "continuous"
    mr = cfg.multirotor()
    if name == "random":
        return RandomPolicy(n_agents, generator=torch.Generator().manual_seed(seed), high=mr.max_speed_m_s if cont else None).act
    if name == "hover":
        return HoverPolicy(n_agents, continuous=cont).act
    if name.startswith("scripted_"):
        if mr is None or cfg.scenario != "cooperative_navigation":
            raise ValueError(f"reference {name!r} needs multirotor cooperative navigation")
        return GoToLandmarkPolicy(n_agents, assignment=name[len("scripted_"):], max_speed_m_s=mr.max_speed_m_s,
                                  world_scale_m=mr.world_scale_m, discrete=not cont).act
    raise ValueError(f"unknown reference {name!r}; choose from {list(REFERENCES)}")


EVAL_SEED = 12345
"""Seed of the evaluation episodes: every run evaluated with it plays the same episode starts."""


@torch.no_grad()
def evaluate(run: str | Path, *, episodes: int = 100, seed: int = EVAL_SEED, checkpoint: str | Path | None = None,
             overrides: dict[str, Any] | None = None, n_envs: int | None = None,
             references: tuple[str, ...] = ("random",), also_score: dict[str, dict] | None = None) -> dict[str, Any]:
    """Greedy evaluation of a run's final policy (or ``checkpoint``) beside reference policies.

    ``run``: a run folder, or a checkpoint file / shipped policy name (its recorded train
    config is the setting). ``overrides`` changes the run's setting (e.g. ``{"attack": "bias",
    "malicious": 2}`` or ``{"defense": "geomed_su"}``) to test the policy elsewhere. Returns the
    team's mean per-agent episode return ``reward`` (± ``reward_std`` over episodes),
    ``collisions`` per agent per episode, ``final_coverage`` (mean over landmarks of the nearest
    agent's distance at the episode's end, scenario units; ``final_coverage_m`` in metres with
    multirotor dynamics; cooperative navigation), ``beta`` (mean over steps, state-update
    defenses), ``tpr`` / ``fpr`` (defenses that name suspects: fraction of liars / honest
    reporters suspected at each episode's last step, NaN where there are none), and the same
    prefixed ``<reference>_`` for every reference (:data:`REFERENCES`; default the uniform random
    policy; ``()`` for none), all on identical episodes (same starts, liars and noise). The
    episode starts depend only on ``seed``, so runs evaluated with the same seed share them.
    ``also_score``: ``{name: scenario_params}`` — the same episodes also scored with the
    scenario's reward under those arguments (``reward_<name>``), e.g. ``{"mpe2": {"local_reward":
    "collisions"}}``; the policy, the observations and any reward-based beta still see the run's reward.
    """
    from agents.checkpoint import load_policy

    cfg = load_run_config(run)
    if overrides:
        cfg = TrainConfig.from_dict({**cfg.to_dict(), **overrides})
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    stored = Path(run) / "beta_calibration.json"
    if cfg.defense_params.get("beta") == "reward" and stored.is_file() and "calibration" in cfg.defense_params:
        cfg = TrainConfig.from_dict({**cfg.to_dict(), "defense_params": {**cfg.defense_params, "calibration": str(stored)}})
    for r in references:
        if r not in REFERENCES:
            raise ValueError(f"unknown reference {r!r}; choose from {list(REFERENCES)}")
    ck = checkpoint or (Path(run) / "checkpoints" / "policy.pt" if Path(run).is_dir() else run)
    policy = load_policy(ck, device=cfg.device)
    if (policy.dynamics["kind"] != cfg.dynamics) or (policy.continuous != (cfg.actions == "continuous")):
        raise ValueError(f"policy acts in {policy.dynamics['kind']} dynamics with {policy.actions['kind']} actions; "
                         f"the setting is {cfg.dynamics} with {cfg.actions} actions")
    B = n_envs or min(episodes, 64)
    out: dict[str, Any] = {"run": str(run), "episodes": 0}
    makers = {"policy": lambda: policy.act, **{r: (lambda r=r: reference_policy(r, cfg, policy.n_agents, seed)) for r in references}}
    scale = cfg.multirotor().world_scale_m if cfg.dynamics == "multirotor" else None
    for name, make in makers.items():
        defense, estimator = build_defense(replace_n_envs(cfg, B), team_size(cfg))
        env, team = build_env(cfg, torch.Generator().manual_seed(seed), n_envs=B, fusion=defense,
                              attack=build_attack(cfg, team_size(cfg)))
        if env.n_agents != policy.n_agents or env.obs_dim != policy.obs_dim:
            raise ValueError(f"policy is for {policy.n_agents} agents / obs_dim {policy.obs_dim}; "
                             f"the env has {env.n_agents} / {env.obs_dim}")
        act = make()
        probe = DefenseProbe(defense, team)
        scorers = {k: _scenario(cfg, sp) for k, sp in (also_score or {}).items()} if name == "policy" else {}
        extra = {k: [] for k in scorers}
        rets, cols, covs, betas, tprs, fprs = [], [], [], [], [], []
        n_batches = math.ceil(episodes / B)
        obs = env.reset(seed=seed)
        for _ in range(n_batches):
            ep_ret = torch.zeros(B, env.n_agents)
            ep_col = torch.zeros(B, env.n_agents)
            ep_extra = {k: torch.zeros(B, env.n_agents) for k in scorers}
            for _t in range(env.max_cycles):
                obs, reward, done, info = env.step(act(obs))
                ep_ret += reward
                for k, sc in scorers.items():
                    ep_extra[k] += sc.reward(env.agent_pos, env.landmark_pos)[0]
                col = info.get("collisions", torch.zeros_like(reward)).float()
                ep_col += col
                if estimator is not None:
                    estimator.update(reward[:, team], penalties(info, reward)[:, team])
                probe.step()
                if bool(done.all()):
                    break
            logs = probe.end_episode(info["malicious"])
            betas.append(logs.get("consensus/beta", float("nan")))
            tprs.append(logs.get("detect/tpr", float("nan")))
            fprs.append(logs.get("detect/fpr", float("nan")))
            rets.append(ep_ret[:, team].mean(-1))
            cols.append(ep_col[:, team].mean(-1))
            for k in scorers:
                extra[k].append(ep_extra[k][:, team].mean(-1))
            if cfg.scenario == "cooperative_navigation":
                covs.append(torch.cdist(env.landmark_pos.double(), env.agent_pos.double()).min(-1).values.mean(-1))
            obs = env.reset()
        r = torch.cat(rets)[:episodes]
        c = torch.cat(cols)[:episodes]
        key = "" if name == "policy" else f"{name}_"
        out[f"{key}reward"] = float(r.mean())
        out[f"{key}reward_std"] = float(r.std()) if r.numel() > 1 else 0.0
        out[f"{key}collisions"] = float(c.mean())
        for k in scorers:
            out[f"reward_{k}"] = float(torch.cat(extra[k])[:episodes].mean())
        if covs:
            cov = float(torch.cat(covs)[:episodes].mean())
            out[f"{key}final_coverage"] = cov
            if scale is not None:
                out[f"{key}final_coverage_m"] = cov * scale
        if name == "policy":
            out["beta"] = _nanmean(betas)
            out["tpr"] = _nanmean(tprs)
            out["fpr"] = _nanmean(fprs)
        out["episodes"] = int(r.numel())
    out["setting"] = {k: getattr(cfg, k) for k in ("scenario", "algo", "defense", "attack", "malicious", "agents",
                                                   "scenario_params", "sensor_noise", "sensing_radius", "sensing_dropout",
                                                   "dynamics", "actions", "max_cycles")}
    return out


def _scenario(cfg: TrainConfig, scenario_params: dict):
    """The run's scenario object with other scenario arguments (to score the same states another way)."""
    from sim.scenarios import SCENARIOS as SCENARIO_CLASSES

    scen_cls, cfg_cls = SCENARIO_CLASSES[cfg.scenario]
    other = TrainConfig.from_dict({**cfg.to_dict(), "scenario_params": {**cfg.scenario_params, **scenario_params}})
    return scen_cls(cfg_cls(**_scenario_kwargs(other)), device=cfg.device)


def _nanmean(xs: list[float]) -> float:
    good = [x for x in xs if x == x]
    return sum(good) / len(good) if good else float("nan")


def replace_n_envs(cfg: TrainConfig, n_envs: int) -> TrainConfig:
    return dataclasses.replace(cfg, n_envs=n_envs)
