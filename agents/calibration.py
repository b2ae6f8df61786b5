"""Automatic calibration of the paper's reward-based beta estimate (Algorithm 1 lines 10-13).

The paper maps ``rho = r_avg - pen_avg`` to the number of liars, ``beta = f(rho, N)``, and
gives only f's range. What rho a swarm gets depends on the scenario, the team size, the
reward option, the step of the episode and how good the policy is, so f has to be measured:
:func:`calibrate_reward_beta` runs the *clean reference run's* final policy (exploring as in
training: actions sampled from its logits with a fixed generator) on fixed episodes with
``k = 0 .. floor(N/2)`` of the team lying (the run's attack model, or the paper's bias when the
run has none) under plain mean fusion, and records the mean running rho after every step
(:class:`agents.consensus.BetaCalibration`, with the k = 0 spread). ``f`` then inverts that
curve at the current step (:func:`agents.consensus.calibrated_beta`). Penalties are the
scenario's ``info["penalties"]`` (collisions among team-mates), so in predator-prey a
capture raises rho and never counts as a penalty.

The result is cached in the clean run's folder (``beta_calibration/<key>.json``) and copied
into every run that uses it (``beta_calibration.json``).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from agents.consensus import BetaCalibration

CALIBRATION_SEED = 20_000
"""Seed of the calibration episodes (apart from training seeds and the evaluation seed)."""

_MATCH = ("scenario", "agents", "scenario_params", "sensor_noise", "sensing_radius", "sensing_dropout", "max_cycles")


@torch.no_grad()
def calibrate_reward_beta(clean_run: str | Path | None, cfg, *, episodes: int = 128, seed: int = CALIBRATION_SEED,
                          cache: bool = True, act=None) -> BetaCalibration:
    """Measure rho per step for 0 .. floor(N/2) liars with the clean run's policy (module docstring).

    Args:
        clean_run: a finished attack-free run folder (its ``config.json`` and final policy).
        cfg: the :class:`agents.train.TrainConfig` of the run to calibrate for: its scenario,
            team size, scenario arguments, noise and sensing must equal the clean run's; its
            attack model (``attack``, ``attack_params``) is the one calibrated (the paper's
            bias N(500, 1000) when it has none).
        episodes: calibration episodes per liar count (one batch).
        act: instead of a run's policy, any ``obs (B, N, D) -> actions (B, N)`` callable (e.g. a
            scripted reference; ``clean_run`` may then be None and nothing is cached).
    """
    from agents.checkpoint import load_policy
    from agents.train import TrainConfig, build_attack, build_env, load_run_config, penalties

    if clean_run is None:
        if act is None:
            raise ValueError("calibration: give a clean run folder or an act callable")
        ref, cache = cfg, False
    else:
        clean_run = Path(clean_run)
        ref = load_run_config(clean_run)
        if ref.attack != "none":
            raise ValueError(f"calibration: {clean_run} is not a clean run (attack={ref.attack!r})")
        diff = [k for k in _MATCH if getattr(ref, k) != getattr(cfg, k)]
        if diff:
            raise ValueError(f"calibration: {clean_run} differs from the run in {diff}")
        if not (clean_run / "summary.json").is_file():
            raise ValueError(f"calibration: {clean_run} is not a finished run (no summary.json)")
    if episodes < 2:
        raise ValueError(f"calibration: episodes must be >= 2, got {episodes}")
    attack, params = (cfg.attack, dict(cfg.attack_params)) if cfg.attack != "none" else ("bias", {"mu": 500.0, "sigma": 1000.0})
    team = cfg.agents
    K = team // 2
    if K < 1:
        raise ValueError(f"calibration: a team of {team} cannot hold a liar minority")
    key = hashlib.sha1(json.dumps([attack, params, episodes, seed, K], sort_keys=True, default=str).encode()).hexdigest()[:12]
    path = clean_run / "beta_calibration" / f"{key}.json" if clean_run is not None else None
    if cache and path.is_file():
        return BetaCalibration.from_dict(json.loads(path.read_text()))
    policy = load_policy(clean_run / "checkpoints" / "policy.pt") if act is None else None
    rows, std0 = [], []
    for k in range(K + 1):
        fields = {**ref.to_dict(), "attack": attack if k else "none", "attack_params": params if k else {},
                  "malicious": k, "defense": "none", "defense_params": {}, "algo": "maddpg", "n_envs": episodes,
                  "progress": False}
        run_cfg = TrainConfig.from_dict(fields)
        env, idx = build_env(run_cfg, torch.Generator().manual_seed(seed), attack=build_attack(run_cfg, team))
        obs = env.reset(seed=seed)
        g = torch.Generator().manual_seed(seed + 1)  # the same action noise for every liar count
        r_sum = torch.zeros(env.n_envs, dtype=torch.float64)
        curve, spread = [], []
        for t in range(env.max_cycles):
            obs, reward, done, info = env.step(policy.act(obs, generator=g) if policy is not None else act(obs))
            r_sum += (reward[:, idx] - penalties(info, reward)[:, idx]).mean(-1).double()
            rho = r_sum / (t + 1)
            curve.append(float(rho.mean()))
            spread.append(float(rho.std()))
            if bool(done.all()):
                break
        rows.append(curve)
        if k == 0:
            std0 = spread
    cal = BetaCalibration(rho=rows, rho_std=std0, source={
        "clean_run": str(clean_run) if clean_run is not None else "(a given policy)", "attack": attack, "attack_params": params, "fusion": "mean",
        "episodes": episodes, "seed": seed, "actions": "sampled from the policy's logits"})
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(cal.to_dict(), indent=1))
    return cal


__all__ = ["CALIBRATION_SEED", "calibrate_reward_beta"]
