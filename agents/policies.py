"""Acting objects: a trained :class:`Policy` (what checkpoints load into), the
:class:`ObservationBuilder` the bridge uses to feed it, and scripted references
(:class:`RandomPolicy`, :class:`HoverPolicy`, :class:`GoToLandmarkPolicy`).

Every policy maps ``obs (B, N, obs_dim)`` to the env's actions: ``(B, N)`` int64
(discrete) or ``(B, N, 2)`` float velocity setpoints in m/s (multirotor, x = east,
y = north). :meth:`Policy.velocity_setpoints` gives (north, east) m/s for any
checkpoint, whatever its dynamics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.learners.common import N_ACTIONS, sample_actions
from agents.networks import AgentMLP

NOOP = 0

__all__ = ["GoToLandmarkPolicy", "HoverPolicy", "ObservationBuilder", "Policy", "RandomPolicy", "greedy_assignment"]


def _as_float_tensor(x, device, dtype=torch.float32) -> Tensor:
    return torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x, dtype=dtype, device=device)


class ObservationBuilder:
    """Cooperative-navigation observations from metres in the NED swarm frame, built with the
    scenario's own ``observation()`` exactly as the batched env builds them.

    ``builder(pos_ned_m, vel_ned_m_s, est_ned_m) -> obs``:

    - ``pos_ned_m``, ``vel_ned_m_s``: ``(N, 2|3)`` or ``(B, N, 2|3)``: each agent's own position
      (north, east[, down]) m and velocity m/s (telemetry; down is ignored);
    - ``est_ned_m``: ``(N, N + L, 2|3)`` or ``(B, N, N + L, 2|3)``: receiver i's fused estimate of
      every entity's position, agents 0..N-1 first (in the policy's agent order), then the L = N
      landmarks;
    - returns ``(B, N, obs_dim)`` float32 (B = 1 for unbatched inputs) in scenario units
      (metres / ``world_scale_m``, x = east, y = north). Non-finite inputs give non-finite rows,
      which :meth:`Policy.act` turns into hover.
    """

    def __init__(self, n_agents: int, world_scale_m: float, *, scenario: str = "cooperative_navigation") -> None:
        from sim.scenarios.cooperative_navigation import CooperativeNavigation, CooperativeNavigationConfig

        if scenario != "cooperative_navigation":
            raise ValueError(f"ObservationBuilder builds cooperative_navigation observations, not {scenario!r}")
        if not (isinstance(world_scale_m, (int, float)) and math.isfinite(world_scale_m) and world_scale_m > 0):
            raise ValueError(f"world_scale_m must be a finite number > 0, got {world_scale_m!r}")
        self.n_agents = int(n_agents)
        self.world_scale_m = float(world_scale_m)
        self.scenario = CooperativeNavigation(CooperativeNavigationConfig(n_agents=self.n_agents))
        self.obs_dim = self.scenario.obs_dim

    def _units(self, ned: Tensor) -> Tensor:
        """``(..., 2|3)`` NED metres -> ``(..., 2)`` (east, north) scenario units."""
        return torch.stack([ned[..., 1], ned[..., 0]], dim=-1) / self.world_scale_m

    def __call__(self, pos_ned_m, vel_ned_m_s, est_ned_m) -> Tensor:
        n = self.n_agents
        pos = _as_float_tensor(pos_ned_m, "cpu", torch.float64)
        vel = _as_float_tensor(vel_ned_m_s, "cpu", torch.float64)
        est = _as_float_tensor(est_ned_m, "cpu", torch.float64)
        if pos.dim() == 2:
            pos, vel, est = pos[None], vel[None], est[None]
        B = pos.shape[0]
        if pos.shape[1:2] != (n,) or pos.shape[-1] not in (2, 3) or vel.shape != pos.shape:
            raise ValueError(f"pos_ned_m / vel_ned_m_s must be (N={n}, 2|3) or (B, N, 2|3), got {tuple(pos.shape)}, {tuple(vel.shape)}")
        if est.shape[:3] != (B, n, 2 * n) or est.shape[-1] not in (2, 3):
            raise ValueError(f"est_ned_m must be (N={n}, N + L={2 * n}, 2|3) or batched, got {tuple(est.shape)}")
        ap, av, e = self._units(pos).float(), self._units(vel).float(), self._units(est).float().contiguous()
        # landmark_pos is only read when est is None; pass receiver 0's view to satisfy the signature
        return self.scenario.observation(ap, av, e[:, 0, n:].contiguous(), e)


class Policy:
    """N agents' actors evaluated together, as loaded from a checkpoint (``agents.checkpoint``).

    Attributes: ``actor``, ``meta``, ``n_agents``, ``obs_dim``, ``actions`` (the checkpoint's
    spec: ``{"kind": "discrete5"}`` or ``{"kind": "velocity_setpoint", "high": v, ...}``),
    ``continuous``, ``dynamics`` (``{"kind": "mpe"}`` or the multirotor config's fields),
    ``world_scale_m`` (trained scale; None for mpe), ``control_dt_s``, ``observation_spec``.

    Greedy (argmax / the deterministic actor) unless a generator is given to ``act`` (discrete
    only). Rows of ``obs`` holding NaN/inf get the hover action (no-op / zero setpoint) and are
    counted in ``nonfinite_rows`` rather than producing garbage actions.
    """

    def __init__(self, actor: AgentMLP, meta: dict[str, Any] | None = None, *, actions: dict | None = None,
                 dynamics: dict | None = None, observation: dict | None = None, source: str | None = None,
                 version: int | None = None) -> None:
        self.actor = actor
        self.meta = dict(meta or {})
        self.n_agents = actor.n_agents
        self.obs_dim = actor.in_dim
        self.n_actions = actor.out_dim
        self.device = next(actor.parameters()).device
        self.nonfinite_rows = 0
        self.actions = dict(actions or {"kind": "discrete5"})
        self.dynamics = dict(dynamics or {"kind": "mpe"})
        self.observation_spec = dict(observation or {})
        self.source, self.version = source, version
        self.continuous = self.actions["kind"] == "velocity_setpoint"
        self.action_high = float(self.actions["high"]) if self.continuous else None
        self.multirotor = None
        if self.dynamics["kind"] == "multirotor":
            from sim.physics import MultirotorConfig

            self.multirotor = MultirotorConfig.from_dict({k: v for k, v in self.dynamics.items() if k != "kind"})
        self.world_scale_m = self.multirotor.world_scale_m if self.multirotor is not None else None
        from sim.physics import DT

        self.control_dt_s = self.multirotor.control_dt_s if self.multirotor is not None else DT
        self.scenario_name = self.meta.get("scenario", "cooperative_navigation")
        self._builders: dict[float, ObservationBuilder] = {}

    # ---- observations -----------------------------------------------------------------------
    def observation(self, pos_ned_m, vel_ned_m_s, est_ned_m, *, world_scale_m: float | None = None) -> Tensor:
        """``(B, N, obs_dim)`` observations from metres NED (see :class:`ObservationBuilder`).

        ``world_scale_m`` defaults to the trained one (multirotor); mpe checkpoints need it
        (they were trained without one); giving a multirotor checkpoint another scale is an error."""
        scale = self._scale(world_scale_m)
        b = self._builders.get(scale)
        if b is None:
            b = self._builders[scale] = ObservationBuilder(self.n_agents, scale, scenario=self.scenario_name)
        return b(pos_ned_m, vel_ned_m_s, est_ned_m)

    def _scale(self, world_scale_m: float | None) -> float:
        if self.world_scale_m is not None:
            if world_scale_m is not None and not math.isclose(world_scale_m, self.world_scale_m):
                raise ValueError(f"policy was trained at world_scale_m={self.world_scale_m}; got {world_scale_m}")
            return self.world_scale_m
        if world_scale_m is None:
            raise ValueError("an mpe-dynamics policy needs world_scale_m (metres per scenario unit) to work in metres")
        return float(world_scale_m)

    def _obs(self, obs) -> Tensor:
        x = _as_float_tensor(obs, self.device)
        if x.dim() == 2:
            x = x.unsqueeze(0)
        if x.dim() != 3 or x.shape[1] != self.n_agents or x.shape[2] > self.obs_dim:
            raise ValueError(f"Policy.act expects obs (B, {self.n_agents}, {self.obs_dim}), got {tuple(x.shape)}")
        if x.shape[2] < self.obs_dim:  # shorter observations are zero-padded, as the env does
            x = torch.nn.functional.pad(x, (0, self.obs_dim - x.shape[2]))
        return x

    # ---- acting ------------------------------------------------------------------------------
    @torch.no_grad()
    def logits(self, obs) -> Tensor:
        """obs ``(B, N, obs_dim)`` (tensor or array) -> the actor's raw outputs ``(B, N, out_dim)``
        (logits; pre-tanh setpoints for velocity_setpoint checkpoints)."""
        return self.actor(torch.nan_to_num(self._obs(obs), nan=0.0, posinf=0.0, neginf=0.0))

    @torch.no_grad()
    def act(self, obs, generator: torch.Generator | None = None) -> Tensor:
        """obs ``(B, N, obs_dim)`` -> the env's actions (``(N, obs_dim)`` obs -> batch of 1):
        ``(B, N)`` int64 (discrete5; with ``generator`` a sample from the logits), or ``(B, N, 2)``
        float32 velocity setpoints in m/s, x = east, y = north (velocity_setpoint)."""
        x = self._obs(obs)
        bad = ~torch.isfinite(x).all(-1)  # (B, N)
        out = self.actor(torch.where(bad.unsqueeze(-1), torch.zeros_like(x), x))
        if self.continuous:
            if generator is not None:
                raise ValueError("a velocity_setpoint policy is deterministic: act() takes no generator")
            a = self.action_high * torch.tanh(out)
            if bool(bad.any()):
                self.nonfinite_rows += int(bad.sum())
                a = torch.where(bad.unsqueeze(-1), torch.zeros_like(a), a)
            return a
        a = sample_actions(out, generator) if generator is not None else out.argmax(-1)
        if bool(bad.any()):
            self.nonfinite_rows += int(bad.sum())
            a = torch.where(bad, torch.full_like(a, NOOP), a)
        return a

    __call__ = act

    @torch.no_grad()
    def velocity_setpoints(self, obs, *, world_scale_m: float | None = None) -> Tensor:
        """obs ``(B, N, obs_dim)`` -> commanded horizontal velocities ``(B, N, 2)`` float32,
        **(north, east) m/s**, whatever the checkpoint's dynamics:

        - velocity_setpoint: the actor's setpoint (``high * tanh``);
        - discrete5, multirotor: ``max_speed_m_s`` x the action's direction (0 = hover);
        - discrete5, mpe: the velocity one mpe2 step gives from the observed own velocity,
          ``(1 - damping) v + accel dt / mass * dir`` units/s, x ``world_scale_m`` (needed).
        Rows with non-finite observations get 0 (hover)."""
        from sim.scenarios import DISCRETE_DIRECTIONS

        if self.multirotor is not None:
            self._scale(world_scale_m)  # a multirotor policy flies at its trained scale only
        a = self.act(obs)
        if self.continuous:
            en = a.float()
        else:
            dirs = torch.tensor(DISCRETE_DIRECTIONS, dtype=torch.float32, device=a.device)[a]  # (B, N, 2) x=east, y=north
            if self.multirotor is not None:
                en = dirs * self.multirotor.max_speed_m_s
            else:
                from sim import physics

                scale = self._scale(world_scale_m)
                x = self._obs(obs)
                v_units = torch.nan_to_num(x[..., 0:2], nan=0.0, posinf=0.0, neginf=0.0)
                accel = self._mpe_accel().to(a.device)[None, :, None]
                en = ((1.0 - physics.DAMPING) * v_units + accel * physics.DT / physics.MASS * dirs) * scale
                bad = ~torch.isfinite(x).all(-1)
                en = torch.where(bad.unsqueeze(-1), torch.zeros_like(en), en)
        return torch.stack([en[..., 1], en[..., 0]], dim=-1)

    def _mpe_accel(self) -> Tensor:
        """(N,) the scenario's per-agent accelerations (mpe2: 5 in cooperative navigation)."""
        from sim.scenarios import SCENARIOS

        tc = self.meta.get("train_config") or {}
        scen_cls, cfg_cls = SCENARIOS[self.scenario_name]
        size = "n_agents" if self.scenario_name == "cooperative_navigation" else "num_adversaries"
        kw = dict(tc.get("scenario_params") or {})
        if self.scenario_name == "cooperative_navigation":
            kw[size] = self.n_agents
        else:
            kw[size] = self.n_agents - int(kw.get("num_good", 1))
        return scen_cls(cfg_cls(**kw)).agent_accel.float()


class RandomPolicy:
    """Uniformly random actions from an explicit generator: discrete ``(B, N)`` in ``[0, n_actions)``,
    or with ``high`` continuous ``(B, N, dim)`` uniform in ``[-high, high]``."""

    def __init__(self, n_agents: int, n_actions: int = N_ACTIONS, generator: torch.Generator | None = None, *,
                 high: float | None = None, dim: int = 2) -> None:
        self.n_agents, self.n_actions, self.high, self.dim = n_agents, n_actions, high, dim
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)

    def act(self, obs) -> Tensor:
        b = obs.shape[0]
        dev = obs.device if isinstance(obs, Tensor) else "cpu"
        if self.high is not None:
            u = torch.rand((b, self.n_agents, self.dim), generator=self.generator)
            return ((u * 2.0 - 1.0) * self.high).to(dev)
        return torch.randint(0, self.n_actions, (b, self.n_agents), generator=self.generator).to(dev)

    __call__ = act


class HoverPolicy:
    """Every agent hovers: the no-op action 0, or a zero velocity setpoint (``continuous``)."""

    def __init__(self, n_agents: int, *, continuous: bool = False, dim: int = 2) -> None:
        self.n_agents, self.continuous, self.dim = n_agents, continuous, dim

    def act(self, obs) -> Tensor:
        b = obs.shape[0]
        dev = obs.device if isinstance(obs, Tensor) else "cpu"
        if self.continuous:
            return torch.zeros(b, self.n_agents, self.dim, device=dev)
        return torch.zeros(b, self.n_agents, dtype=torch.int64, device=dev)

    __call__ = act


def greedy_assignment(dist: Tensor) -> Tensor:
    """Greedy assignment, batched: ``dist (B, N, L)`` -> ``(B, N)`` landmark per agent (-1 = none).

    Repeatedly takes the closest unassigned (agent, landmark) pair; NaN distances never match.
    """
    B, N, L = dist.shape
    d = torch.nan_to_num(dist.clone(), nan=math.inf, posinf=math.inf)  # (nan_to_num's default turns inf finite)
    out = torch.full((B, N), -1, dtype=torch.int64, device=dist.device)
    ar = torch.arange(B, device=dist.device)
    for _ in range(min(N, L)):  # a loop over assignments, batched over B
        flat = d.reshape(B, -1)
        best = flat.argmin(-1)
        okb = torch.isfinite(flat[ar, best])
        a, lm = best // L, best % L
        out[ar[okb], a[okb]] = lm[okb]
        d[ar[okb], a[okb], :] = math.inf
        d[ar[okb], :, lm[okb]] = math.inf
    return out


class GoToLandmarkPolicy:
    """Scripted cooperative-navigation reference for multirotor dynamics, on the (fused)
    observations: each agent flies to a landmark with ``setpoint = gain * error`` (m/s, capped
    at ``max_speed_m_s``; the bridge's ScriptedPolicy law). ``assignment``:

    - ``"greedy"``: closest (agent, landmark) pair first, on each agent's own view (the bridge's
      ScriptedPolicy);
    - ``"index"``: agent i flies to landmark i (the designated reward's target);
    - ``"nearest"``: every agent to its nearest landmark.

    ``discrete=True`` returns the discrete setpoint direction closest to that setpoint.
    """

    ASSIGNMENTS = ("greedy", "index", "nearest")

    def __init__(self, n_agents: int, *, assignment: str = "greedy", gain_1_s: float = 1.0, max_speed_m_s: float = 5.0,
                 world_scale_m: float = 10.0, discrete: bool = False) -> None:
        if assignment not in self.ASSIGNMENTS:
            raise ValueError(f"assignment must be one of {list(self.ASSIGNMENTS)}, got {assignment!r}")
        self.n_agents, self.assignment = n_agents, assignment
        self.gain_1_s, self.max_speed_m_s, self.world_scale_m, self.discrete = gain_1_s, max_speed_m_s, world_scale_m, discrete

    def act(self, obs) -> Tensor:
        from sim.scenarios import DISCRETE_DIRECTIONS

        x = _as_float_tensor(obs, obs.device if isinstance(obs, Tensor) else "cpu")
        B, n = x.shape[0], self.n_agents
        lm = x[..., 4:4 + 2 * n].reshape(B, n, n, 2)  # (B, recv, landmark, 2) relative
        if self.assignment == "index":
            tgt = lm[:, torch.arange(n), torch.arange(n)]  # (B, N, 2)
        elif self.assignment == "nearest":
            k = lm.norm(dim=-1).argmin(-1)  # (B, N)
            tgt = torch.gather(lm, 2, k[..., None, None].expand(B, n, 1, 2)).squeeze(2)
        else:
            other = x[..., 4 + 2 * n:4 + 2 * n + 2 * (n - 1)].reshape(B, n, n - 1, 2)
            ag = torch.zeros(B, n, n, 2, dtype=x.dtype, device=x.device)  # receiver's view of every agent, relative
            keep = ~torch.eye(n, dtype=torch.bool, device=x.device)
            ag[:, keep] = other.reshape(B, n * (n - 1), 2)
            d = (ag[:, :, :, None, :] - lm[:, :, None, :, :]).norm(dim=-1)  # (B, recv, agent, landmark)
            assign = greedy_assignment(d.reshape(B * n, n, n)).reshape(B, n, n)
            mine = assign[:, torch.arange(n), torch.arange(n)].clamp(min=0)  # (B, N)
            tgt = torch.gather(lm, 2, mine[..., None, None].expand(B, n, 1, 2)).squeeze(2)
        sp = self.gain_1_s * tgt * self.world_scale_m
        sp = sp * torch.clamp(self.max_speed_m_s / sp.norm(dim=-1, keepdim=True).clamp(min=1e-9), max=1.0)
        sp = torch.nan_to_num(sp, nan=0.0, posinf=0.0, neginf=0.0)
        if not self.discrete:
            return sp
        dirs = torch.tensor(DISCRETE_DIRECTIONS, dtype=sp.dtype, device=sp.device) * self.max_speed_m_s
        return (sp[..., None, :] - dirs).norm(dim=-1).argmin(-1)

    __call__ = act


SCRIPTED = ("nearest", "by_index", "hungarian")
"""Scripted cooperative-navigation references (:class:`ScriptedNavigation`)."""


class ScriptedNavigation:
    """Hand-written cooperative-navigation policies that act on the observation like a learner.

    Each agent picks a target landmark from its own observation (``[vel, pos, landmark_rel (2N),
    other_rel (2(N-1)), comm]``) and steers to it:

    - ``nearest``: the landmark nearest to it;
    - ``by_index``: landmark i for agent i (the designated reward's assignment);
    - ``hungarian``: its landmark under the assignment of agents to landmarks that minimises the
      summed distance (``scipy.optimize.linear_sum_assignment``), solved by each agent on its own
      estimates of every agent's and landmark's position.

    Steering: desired velocity ``gain * relative target`` (capped at ``max_speed``); the discrete
    action is the direction (of the 4) that best reduces the velocity error, or the no-op when the
    error is below ``deadband``. Because they read the observation, the scripts see exactly what a
    learner sees: under attack or partial sensing they are misled the same way. The defaults
    (gain 4, deadband 0.2) were the best of gains {1, 2, 4} x deadbands {0.05, 0.2} on 256
    episodes of seed 1 at N = 3, 5, 9 (the references are measured on other episodes).
    """

    def __init__(self, kind: str, n_agents: int, *, gain: float = 4.0, max_speed: float = 1.0,
                 deadband: float = 0.2) -> None:
        if kind not in SCRIPTED:
            raise ValueError(f"ScriptedNavigation: kind must be one of {list(SCRIPTED)}, got {kind!r}")
        self.kind, self.n_agents = kind, n_agents
        self.gain, self.max_speed, self.deadband = gain, max_speed, deadband
        self._dirs = torch.tensor([(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)])

    def targets(self, obs: Tensor) -> Tensor:
        """obs ``(B, N, 6N)`` -> each agent's target relative position ``(B, N, 2)``."""
        B, N = obs.shape[0], self.n_agents
        lm = obs[:, :, 4:4 + 2 * N].reshape(B, N, N, 2)  # (B, agent, landmark, 2) relative
        if self.kind == "by_index":
            return lm[:, torch.arange(N), torch.arange(N)]
        dist = torch.linalg.vector_norm(lm, dim=-1)  # (B, N, L)
        if self.kind == "nearest":
            return torch.gather(lm, 2, dist.argmin(-1)[:, :, None, None].expand(B, N, 1, 2)).squeeze(2)
        from scipy.optimize import linear_sum_assignment

        others = obs[:, :, 4 + 2 * N:4 + 2 * N + 2 * (N - 1)].reshape(B, N, N - 1, 2)
        out = torch.empty(B, N, 2)
        lm_np = lm.double().numpy()
        oth_np = others.double().numpy()
        for b in range(B):
            for i in range(N):
                agents = np.insert(oth_np[b, i], i, 0.0, axis=0)  # (N, 2): every agent relative to agent i
                cost = np.linalg.norm(agents[:, None, :] - lm_np[b, i][None, :, :], axis=-1)  # (agent, landmark)
                rows, cols = linear_sum_assignment(cost)
                out[b, i] = torch.from_numpy(lm_np[b, i, cols[rows == i][0]])
        return out

    @torch.no_grad()
    def act(self, obs) -> Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32).cpu()
        vel = x[:, :, 0:2]
        want = self.gain * self.targets(x)
        speed = torch.linalg.vector_norm(want, dim=-1, keepdim=True)
        want = want * (self.max_speed / speed.clamp_min(self.max_speed))
        err = want - vel
        a = (err @ self._dirs.T).argmax(-1) + 1  # (B, N) in 1..4
        still = torch.linalg.vector_norm(err, dim=-1) < self.deadband
        return torch.where(still, torch.zeros_like(a), a)

    __call__ = act


class ScriptedChase:
    """Predator-prey reference: every predator steers at the first prey's estimated position (from its
    observation, ``[vel, pos, obstacle_rel (2L), other_rel (2(N-1)), prey_vel]``); the prey hover.
    Steering as :class:`ScriptedNavigation`."""

    def __init__(self, n_predators: int, n_prey: int = 1, n_obstacles: int = 2, *, gain: float = 4.0,
                 max_speed: float = 1.0, deadband: float = 0.05) -> None:
        self.na, self.ng, self.nl = n_predators, n_prey, n_obstacles
        self.n_agents = n_predators + n_prey
        self.gain, self.max_speed, self.deadband = gain, max_speed, deadband
        self._dirs = torch.tensor([(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)])

    @torch.no_grad()
    def act(self, obs) -> Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32).cpu()[:, : self.na]
        prey = 4 + 2 * self.nl + 2 * (self.na - 1)  # the first prey in each predator's "others"
        want = self.gain * x[:, :, prey:prey + 2]
        speed = torch.linalg.vector_norm(want, dim=-1, keepdim=True)
        want = want * (self.max_speed / speed.clamp_min(self.max_speed))
        err = want - x[:, :, 0:2]
        a = (err @ self._dirs.T).argmax(-1) + 1
        a = torch.where(torch.linalg.vector_norm(err, dim=-1) < self.deadband, torch.zeros_like(a), a)
        return torch.cat([a, torch.zeros(a.shape[0], self.ng, dtype=torch.int64)], dim=1)

    __call__ = act
