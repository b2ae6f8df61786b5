"""Closed-loop evaluation: the same episodes flown in the batched sim and through the SITL + gateway + ``fly``.

An episode is drawn by the batched env of the policy's recorded setting (``agents.train.build_env`` with
``torch.Generator().manual_seed(seed)`` and ``env.reset(seed=seed)``): start positions, landmarks and
liars. It is then flown twice:

- **sim**: ``env.step(policy.act(obs))`` for ``max_cycles`` steps (the batched env, its fusion);
- **sitl**: the embedded SITL swarm (:class:`sim.sitl.Swarm`, vehicles spawned on the ground at the
  episode's start positions, the same landmarks, the same liars with the same attack, peer noise =
  the setting's sensor noise) with the policy's own velocity loop (``SitlConfig.multirotor``), the
  consensus :class:`bridge.gateway.Gateway` and :class:`bridge.fly.FlightController` closing the
  loop over real MAVLink bytes (pymavlink-encoded, decoded by the bridge's ``Decoder``) in
  **lock-step on simulated time** (:class:`LockStepLoop`: no sockets, no wall clock). The vehicles
  arm, take off to ``takeoff_alt_m`` and enter OFFBOARD; the episode's ``max_cycles`` policy steps
  start when every vehicle is in the fly phase (the policy steps once per fused cycle, 10 Hz).

Both are scored by the same function, the scenario's ``reward(agent_pos, landmark_pos)`` on the true
positions after each step (scenario units), plus the final distance of each agent to its designated
landmark (agent i -> landmark i) and of each landmark to its nearest agent, in metres, and collisions.
``closed_loop_table`` runs seeds x {clean, liars} for a shipped (or any multirotor) policy and the
scripted reference; ``swarmguard eval POLICY --sitl`` prints it (docs/bridge.md).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from bridge.decode import Decoder
from bridge.fly import CheckpointPolicy, FlightController, FlyConfig, ScriptedPolicy
from bridge.gateway import Gateway, GatewayConfig
from bridge.links import dialect
from sim.sitl.linkfault import FAULT_COUNTER_NAMES, FaultChannel, check_faults, fault_for

__all__ = ["LockStepLoop", "closed_loop_table", "episode", "format_table"]

_m = dialect()


class LockStepLoop:
    """Gateway + controllers and the SITL swarm in one loop on simulated time, real MAVLink bytes both ways.

    ``step(dt_s)`` advances the swarm to ``t + dt_s``, delivers each vehicle's messages (packed by its own
    pymavlink encoder, decoded by :class:`bridge.decode.Decoder`) to the gateway and the controllers, ticks the
    controllers and delivers what they send (packed as the GCS) to the addressed vehicles.

    Link faults: the swarm's ``SitlConfig.link_faults`` (or ``faults``) act on these byte streams as at the SITL's
    network edge (:mod:`sim.sitl.net`): the same seeded :class:`sim.sitl.linkfault.FaultChannel` per vehicle and
    direction decides, per packet (tx, vehicle -> gateway) or per message (rx, gateway -> vehicle), whether it is
    lost and with which delays its copies arrive; delayed ones are delivered at the first step at or after their
    simulated arrival time, in order. ``fault_counters()`` sums the channels' ``fault_*`` counters."""

    def __init__(self, swarm: Any, gateway: Gateway, controllers: list[Any], faults: tuple[Any, ...] | None = None) -> None:
        self.sw, self.gw, self.ctls = swarm, gateway, controllers
        self.encs = [_m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(swarm.n)]
        self.gcs = _m.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec, self.vdec = Decoder(), Decoder(own_sysid=0)
        self.t = 0.0
        self.cycles = 0
        faults = tuple(swarm.cfg.link_faults if faults is None else faults)
        check_faults(faults, swarm.n)
        self.faults: dict[tuple[int, str], FaultChannel] = {}
        for i in range(swarm.n):
            for d in ("tx", "rx"):
                f = fault_for(faults, i + 1, d)
                if f is not None:
                    self.faults[(i, d)] = FaultChannel(f, i + 1, d)
        self._later: list[tuple[float, int, Callable[[], None]]] = []  # (arrival t, order, delivery)
        self._order = 0

    def _through(self, i: int, direction: str, deliver: Callable[[], None]) -> None:
        ch = self.faults.get((i, direction))
        if ch is None:
            deliver()
            return
        for d in ch.delays(self.t):
            if d <= 0:
                deliver()
            else:
                self._order += 1
                heapq.heappush(self._later, (self.t + d, self._order, deliver))

    def fault_counters(self) -> dict[str, int]:
        tot = dict.fromkeys(FAULT_COUNTER_NAMES, 0)
        for ch in self.faults.values():
            for k, v in ch.counters.items():
                tot[k] += v
        return tot

    def _to_gateway(self, i: int, msg: Any) -> None:
        data = bytes(msg.pack(self.encs[i]))
        self.encs[i].seq = (self.encs[i].seq + 1) % 256
        self._through(i, "tx", lambda: self._gateway_bytes(data))

    def _gateway_bytes(self, data: bytes) -> None:
        for d in self.dec.feed(data, datagram=True):
            self.cycles += len(self.gw.handle(d, self.t))
            for c in self.ctls:
                self._send(c.handle(d, self.t))

    def _vehicle_msg(self, i: int, d: Any) -> None:
        for r in self.sw.handle(i, d, self.t):
            self._to_gateway(i, r)

    def _send(self, out: list[tuple[int, Any]] | None) -> None:
        for sysid, msg in out or ():
            data = bytes(msg.pack(self.gcs))
            self.gcs.seq = (self.gcs.seq + 1) % 256
            targets = range(self.sw.n) if not sysid else [sysid - 1]
            for d in self.vdec.feed(data, datagram=True):
                for i in targets:
                    if 0 <= i < self.sw.n:
                        self._through(i, "rx", lambda i=i, d=d: self._vehicle_msg(i, d))

    def step(self, dt_s: float = 0.025) -> None:
        self.t = round(self.t + dt_s, 9)
        while self._later and self._later[0][0] <= self.t + 1e-9:
            heapq.heappop(self._later)[2]()
        for i, msg in self.sw.tick(self.t):
            self._to_gateway(i, msg)
        for c in self.ctls:
            self._send(c.tick(self.t))

    def run_until(self, t_end_s: float, until: Callable[[], bool], dt_s: float = 0.025) -> bool:
        """Step until ``until()`` or simulated ``t_end_s``; returns ``until()``."""
        while self.t < t_end_s - 1e-9:
            self.step(dt_s)
            if until():
                return True
        return until()


def _setting(policy_name: str, liars: bool):
    from agents.checkpoint import load_policy
    from agents.train import TrainConfig, load_run_config

    cfg = load_run_config(policy_name)
    if not liars:
        cfg = TrainConfig.from_dict({**cfg.to_dict(), "attack": "none", "malicious": 0})
    elif cfg.attack == "none":  # trained without liars: "with liars" is the demo's (the paper's bias on 40 % of the team)
        cfg = TrainConfig.from_dict({**cfg.to_dict(), "attack": "bias", "attack_params": {}, "malicious": int(0.4 * cfg.agents)})
    return cfg, load_policy(policy_name)


def _score(scen: Any, traj_units: np.ndarray, lm_units: np.ndarray, scale_m: float) -> dict[str, float]:
    """traj (T + 1, N, 2) positions in scenario units (start, then after each step) -> reward / collisions / distances."""
    ap = torch.as_tensor(traj_units[1:], dtype=torch.float64)  # (T, N, 2) as a batch of T
    lp = torch.as_tensor(lm_units, dtype=torch.float64)[None].expand(ap.shape[0], -1, -1)
    rew, col, _ = scen.reward(ap, lp)
    fin = traj_units[-1]
    d = np.linalg.norm(fin[:, None, :] - lm_units[None, :, :], axis=-1)  # (N, L)
    return {"reward": float(rew.sum(0).mean()), "collisions": float(col.double().sum(0).mean()),
            "final_dist_assigned_m": float(np.diag(d).mean() * scale_m), "final_dist_nearest_m": float(d.min(0).mean() * scale_m)}


def episode(policy_name: str, seed: int, *, liars: bool, scripted: bool = False, autopilot: str = "px4",
            horizon_s: float = 60.0) -> dict[str, Any]:
    """One episode (see the module docstring) flown in the sim and through the SITL loop -> ``{"sim": ..., "sitl": ...}``."""
    from agents.train import build_attack, build_defense, build_env, reference_policy, replace_n_envs, team_size
    from sim.attacks import attack_from_dict
    from sim.sitl import SitlConfig, Swarm

    cfg, pol = _setting(policy_name, liars)
    mr = pol.multirotor
    if mr is None:
        raise ValueError(f"{policy_name}: closed-loop evaluation needs a multirotor checkpoint")
    scale = mr.world_scale_m
    defense, _ = build_defense(replace_n_envs(cfg, 1), team_size(cfg))
    env, _ = build_env(cfg, torch.Generator().manual_seed(seed), n_envs=1, fusion=defense, attack=build_attack(cfg, team_size(cfg)))
    obs = env.reset(seed=seed)
    start = env.agent_pos[0].double().numpy().copy()  # (N, 2) east, north units
    lms = env.landmark_pos[0].double().numpy().copy()
    liar_idx = tuple(int(i) for i in torch.nonzero(env.malicious[0]).flatten()) if cfg.attack != "none" else ()
    act = reference_policy("scripted_greedy", cfg, pol.n_agents, seed) if scripted else pol.act
    traj = [start]
    for _ in range(env.max_cycles):
        obs, _, _, _ = env.step(act(obs))
        traj.append(env.agent_pos[0].double().numpy().copy())
    out: dict[str, Any] = {"seed": seed, "liars": [i + 1 for i in liar_idx], "sim": _score(env.scenario, np.stack(traj), lms, scale)}

    # ---- the same episode through SITL + gateway + fly ----
    undefended = cfg.defense == "none"  # the comparison flies without any of the defense: mean fusion, no claim bound,
    fcfg = FlyConfig(suspects_on_consensus=not undefended)  # suspects on their own views
    ctl_pol = ScriptedPolicy(fcfg) if scripted else CheckpointPolicy(policy_name, fcfg)
    alt = fcfg.takeoff_alt_m
    attack = None
    if liar_idx:
        attack = attack_from_dict({"model": cfg.attack, **cfg.attack_params, "malicious": liar_idx}, where="attack")
    n = pol.n_agents
    scfg = SitlConfig(n_vehicles=n, autopilot=autopilot, multirotor=mr, world_scale_m=scale, seed=seed,
                      spawn_ned_m=tuple((float(p[1] * scale), float(p[0] * scale), 0.0) for p in start),
                      landmarks_ned_m=tuple((float(p[1] * scale), float(p[0] * scale), -alt) for p in lms),
                      byzantine=tuple(i + 1 for i in liar_idx), attack=attack, peer_noise_std_m=cfg.sensor_noise * scale,
                      takeoff_alt_m=alt)
    origin = (scfg.home_lat_deg, scfg.home_lon_deg, scfg.home_alt_m)
    gw = Gateway(GatewayConfig(defense=cfg.defense if cfg.defense != "none" else "mean", origin=origin,  # undefended: mean
                               max_claim_distance_m=1e9 if undefended else GatewayConfig.max_claim_distance_m,
                               sysids=tuple(range(1, n + 1)), landmark_ids=tuple(range(len(lms))),
                               residual_noise_m=scfg.peer_noise_std_m))  # honest sensing noise: not a liar's residual
    ctl = FlightController(gw, ctl_pol, fcfg)
    sw = Swarm(scfg)
    loop = LockStepLoop(sw, gw, [ctl])
    steps = (lambda: ctl.counters["policy_steps"]) if scripted else (lambda: ctl_pol.steps)
    all_fly = loop.run_until(horizon_s, lambda: len(ctl.flying()) == n)
    sitl: dict[str, Any] = {"airborne": all_fly, "phases": {s: ctl.phase(s) for s in sorted(ctl.vehicles)}}
    if all_fly:
        t_fly = loop.t
        s0 = steps()
        traj_s = [sw.pos[:, [1, 0]].double().numpy().copy() / scale]
        k = s0
        while steps() - s0 < env.max_cycles + 1 and loop.t < horizon_s:
            loop.step()
            if steps() != k:  # a new policy step: the previous setpoint has acted for one control period
                k = steps()
                traj_s.append(sw.pos[:, [1, 0]].double().numpy().copy() / scale)
        traj_s = np.stack(traj_s[: env.max_cycles + 1])
        sitl.update(_score(env.scenario, traj_s, lms, scale))
        sitl.update({"takeoff_s": round(t_fly, 3), "takeoff_drift_m": float(np.linalg.norm(traj_s[0] - start, axis=-1).max() * scale),
                     "steps": len(traj_s) - 1})
    out["sitl"] = sitl
    return out


def closed_loop_table(policy_name: str = "coop_nav_n3", seeds: tuple[int, ...] = (0, 1, 2), *, scripted: bool = True,
                      autopilot: str = "px4", progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Rows (policy | scripted) x (clean | liars): sim vs sitl means over ``seeds`` (and each seed's figures)."""
    rows = []
    for who in (["policy", "scripted"] if scripted else ["policy"]):
        for liars in (False, True):
            eps = []
            for s in seeds:
                eps.append(episode(policy_name, s, liars=liars, scripted=who == "scripted", autopilot=autopilot))
                if progress:
                    progress(f"{who} liars={liars} seed={s}: sim {eps[-1]['sim']['reward']:.2f} sitl {eps[-1]['sitl'].get('reward', math.nan):.2f}")
            row: dict[str, Any] = {"policy": policy_name if who == "policy" else "scripted", "liars": liars, "seeds": list(seeds)}
            for where in ("sim", "sitl"):
                for key in ("reward", "collisions", "final_dist_assigned_m", "final_dist_nearest_m"):
                    vals = np.asarray([e[where].get(key, math.nan) for e in eps], dtype=np.float64)
                    row[f"{where}_{key}"] = float(vals.mean())
                    row[f"{where}_{key}_range"] = [float(vals.min()), float(vals.max())]
            r_sim, r_sitl = row["sim_reward"], row["sitl_reward"]
            row["reward_gap_pct"] = float(100.0 * (r_sitl - r_sim) / abs(r_sim)) if r_sim else math.nan
            row["episodes"] = eps
            rows.append(row)
    return {"policy": policy_name, "autopilot": autopilot, "seeds": list(seeds), "rows": rows}


def format_table(res: dict[str, Any]) -> str:
    """A markdown table of :func:`closed_loop_table`'s rows (means over seeds, [min, max])."""
    lines = ["| policy | liars | reward sim | reward SITL | gap % | dist to assigned sim (m) | SITL (m) | nearest sim (m) | SITL (m) | collisions sim | SITL |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda r, k: f"{r[k]:.2f} [{r[k + '_range'][0]:.2f}, {r[k + '_range'][1]:.2f}]"  # noqa: E731
    for r in res["rows"]:
        lines.append(f"| {r['policy']} | {'yes' if r['liars'] else 'no'} | {f(r, 'sim_reward')} | {f(r, 'sitl_reward')} | {r['reward_gap_pct']:+.1f} | "
                     f"{f(r, 'sim_final_dist_assigned_m')} | {f(r, 'sitl_final_dist_assigned_m')} | {f(r, 'sim_final_dist_nearest_m')} | "
                     f"{f(r, 'sitl_final_dist_nearest_m')} | {r['sim_collisions']:.2f} | {r['sitl_collisions']:.2f} |")
    return "\n".join(lines)
