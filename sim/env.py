"""Batched multi-agent environments: ``make_env(name, ...) -> VecEnv``.

B independent environments of one scenario, stepped together in torch with
the batch dimension first and no Python loop over agents, entities or envs.
Physics, rewards and observations are mpe2's (see ``sim.scenarios``); the
equivalence is tested against mpe2 itself (``tests/test_sim_mpe2_equivalence.py``).

Communication (``sim.comm``): when an attack or sensor noise is configured,
every agent reports the absolute position of every entity to its team, liars'
reports are corrupted (``sim.attacks``), each receiver fuses the reports with
the ``fusion`` (default :class:`sim.comm.MeanFusion`) and its observation of
other entities is ``estimate - own true position``. Own position and velocity
(and the prey velocities in predator-prey) are always true. With
``attack=None``, ``sensor_noise=0`` and full sensing the communication path is
skipped and observations are exactly mpe2's. ``sensing`` (:class:`sim.comm.SensingConfig`)
limits what each agent perceives (radius, dropout); the fusion then gets a
``(B, R, E)`` mask of which reports exist, and an entity nobody perceives shows
in an observation at relative position 0.

Dynamics (``dynamics=``): ``"mpe"`` (default) is mpe2's point-mass world (actions are
forces, soft contacts push agents apart). ``"multirotor"`` makes the action a horizontal
velocity setpoint in m/s tracked by :func:`sim.physics.velocity_loop` with a
:class:`sim.physics.MultirotorConfig` (first-order response, acceleration limit, speed
cap), one step per control period (0.1 s): continuous actions ``(B, N, 2)`` m/s
(x = east, y = north) in the box ``[-max_speed_m_s, max_speed_m_s]^2``, or discrete
``(B, N)`` in ``[0, 5)`` meaning hover / full speed -x, +x, -y, +y. The state, rewards,
observations, attacks and fusion stay in scenario units (metres / ``world_scale_m``);
there are no contact forces (a velocity-controlled multirotor is not pushed apart), so
collisions are only counted and penalised by the reward, as in mpe2.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sim.attacks import AttackConfig, apply_attack, check_attack_for_env, sample_malicious
from sim.comm import Fusion, MeanFusion, SensingConfig, perceive, sensing_mask
from sim.physics import MultirotorConfig, contact_forces, integrate, velocity_loop
from sim.scenarios import DISCRETE_DIRECTIONS, SCENARIOS, Scenario

__all__ = ["DTYPES", "DYNAMICS", "SCENARIO_NAMES", "VecEnv", "comm_seed", "make_env"]

SCENARIO_NAMES = tuple(SCENARIOS)
"""Scenario names accepted by :func:`make_env`."""

DYNAMICS = ("mpe", "multirotor")
"""Dynamics :func:`make_env` accepts (see the module docstring)."""

DTYPES = (torch.float32, torch.float64)
"""State dtypes :func:`make_env` accepts (half precision breaks mpe2's contact physics)."""


def comm_seed(seed: int) -> int:
    """Seed of the communication generator for a state seed ``seed``.

    A fixed, well-mixed function (numpy's ``SeedSequence``) so the state stream (initial
    positions) and the comm stream (liar draws, sensor noise, attack noise) never overlap:
    turning an attack or noise on or off leaves every episode's start unchanged.
    """
    ss = np.random.SeedSequence(entropy=int(seed) % 2**64, spawn_key=(0x5EED, 0xC0AA))
    return int(ss.generate_state(1, np.uint64)[0])


def _same_device(a: torch.device | str, b: torch.device | str) -> bool:
    """Whether two devices are the same one (``cuda`` = the current cuda device)."""
    a, b = torch.device(a), torch.device(b)
    if a.type != b.type:
        return False
    if a.type == "cpu" or a.index == b.index:
        return True

    def index(d: torch.device) -> int:
        if d.index is not None:
            return d.index
        mod = getattr(torch, d.type, None)
        return int(mod.current_device()) if mod is not None and hasattr(mod, "current_device") else 0

    return index(a) == index(b)


def _check_generator(name: str, generator: Any, device: torch.device) -> torch.Generator:
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"{name} must be a torch.Generator, got {type(generator).__name__}")
    if not _same_device(generator.device, device):
        raise ValueError(
            f"{name} is on {generator.device} but the env is on {device}: create it with "
            f"torch.Generator(device={str(device)!r})"
        )
    return generator


class VecEnv:
    """B environments of one scenario, stepped together (see module docstring).

    Attributes:
        n_envs (B), n_agents (N), obs_dim (max over agents), obs_dims (per agent),
        n_actions (5), max_cycles, agent_names, device, dtype, scenario,
        continuous_actions, attack, fusion, sensor_noise, generator,
        dynamics ("mpe" | "multirotor"), multirotor (its MultirotorConfig or None),
        action_dim (continuous action length: 5 mpe, 2 multirotor), action_low / action_high
        (bounds of each continuous component: 0 / 1 mpe, -/+ max_speed_m_s multirotor),
        dt_s (seconds per step: 0.1).
    State (read-only for callers; use :meth:`set_state` to write):
        agent_pos, agent_vel ``(B, N, 2)``, landmark_pos ``(B, L, 2)``,
        malicious ``(B, N)`` bool, t (steps taken this episode).
    """

    n_actions = 5

    def __init__(
        self,
        scenario: Scenario,
        *,
        n_envs: int,
        max_cycles: int,
        continuous_actions: bool,
        attack: AttackConfig | None,
        fusion: Fusion | None,
        sensor_noise: float,
        generator: torch.Generator | None,
        device: torch.device | str,
        dtype: torch.dtype,
        landmarks: Tensor | None = None,
        comm_generator: torch.Generator | None = None,
        sensing: SensingConfig | None = None,
        dynamics: str = "mpe",
        multirotor: MultirotorConfig | None = None,
    ) -> None:
        if sensing is not None and not isinstance(sensing, SensingConfig):
            raise TypeError(f"sensing must be a sim.comm.SensingConfig or None, got {type(sensing).__name__}")
        if dynamics not in DYNAMICS:
            raise ValueError(f"dynamics must be one of {list(DYNAMICS)}, got {dynamics!r}")
        if multirotor is not None and not isinstance(multirotor, MultirotorConfig):
            raise TypeError(f"multirotor must be a sim.physics.MultirotorConfig or None, got {type(multirotor).__name__}")
        if multirotor is not None and dynamics != "multirotor":
            raise ValueError("multirotor= (a MultirotorConfig) needs dynamics='multirotor'")
        if not isinstance(n_envs, int) or isinstance(n_envs, bool) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
        if not isinstance(max_cycles, int) or isinstance(max_cycles, bool) or max_cycles < 1:
            raise ValueError(f"max_cycles must be an int >= 1, got {max_cycles!r}")
        if isinstance(sensor_noise, bool) or not isinstance(sensor_noise, (int, float)) or not math.isfinite(sensor_noise) or sensor_noise < 0:
            raise ValueError(f"sensor_noise must be a finite number >= 0, got {sensor_noise!r}")
        if attack is not None and not isinstance(attack, AttackConfig):
            raise TypeError(f"attack must be an AttackConfig or None, got {type(attack).__name__}")
        if fusion is not None and not callable(fusion):
            raise TypeError(f"fusion must be callable (the Fusion protocol), got {type(fusion).__name__}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
        self.device = torch.device(device)
        if generator is None:
            generator = torch.Generator(device=self.device)
        generator = _check_generator("generator", generator, self.device)
        if comm_generator is None:
            comm_generator = torch.Generator(device=self.device)
            comm_generator.manual_seed(comm_seed(generator.initial_seed()))
        comm_generator = _check_generator("comm_generator", comm_generator, self.device)
        self.scenario = scenario
        self.n_envs = n_envs
        self.n_agents = scenario.n_agents
        self.n_landmarks = scenario.n_landmarks
        self.obs_dims = scenario.obs_dims
        self.obs_dim = scenario.obs_dim
        self.agent_names = scenario.agent_names
        self.max_cycles = max_cycles
        self.continuous_actions = bool(continuous_actions)
        self.dynamics = dynamics
        self.multirotor: MultirotorConfig | None = (multirotor or MultirotorConfig()) if dynamics == "multirotor" else None
        if self.multirotor is not None:
            vmax = self.multirotor.max_speed_m_s
            self.action_dim, self.action_low, self.action_high = 2, -vmax, vmax
            self.dt_s = self.multirotor.control_dt_s
        else:
            self.action_dim, self.action_low, self.action_high = 5, 0.0, 1.0
            from sim.physics import DT

            self.dt_s = DT
        self.attack = attack
        self.fusion: Fusion = fusion if fusion is not None else MeanFusion()
        self._team_fusion = MeanFusion()
        self.sensor_noise = float(sensor_noise)
        self.generator = generator
        """State RNG: initial positions only (``reset(seed)`` reseeds it)."""
        self.comm_generator = comm_generator
        """Comm RNG: liar draws, sensor noise, attack noise (``reset(seed)`` reseeds it with ``comm_seed(seed)``)."""
        self.dtype = dtype
        self.sensing = sensing if sensing is not None and sensing.partial else None
        """Partial sensing limits (None = every agent perceives every entity)."""
        self.comm_active = attack is not None or self.sensor_noise > 0 or self.sensing is not None
        self._last_seen: Tensor | None = None
        if attack is not None:
            check_attack_for_env(attack, scenario.dim_p, self.sensor_noise)
        if attack is not None and attack.malicious is not None:
            bad = [i for i in attack.malicious if i >= self.n_agents]
            if bad:
                raise ValueError(f"attack.malicious: indices {bad} out of range for {self.n_agents} agents")
            outside = [i for i in attack.malicious if not bool(scenario.swarm[i])]
            if outside:
                swarm = [scenario.agent_names[i] for i in range(self.n_agents) if bool(scenario.swarm[i])]
                raise ValueError(
                    f"attack.malicious: agent {outside[0]} ({scenario.agent_names[outside[0]]}) is not in the "
                    f"reporting swarm {swarm}; only the swarm's reports are attacked"
                )

        s = scenario
        self._dirs = torch.tensor(DISCRETE_DIRECTIONS, device=self.device, dtype=dtype)  # (5, 2)
        if self.multirotor is not None:
            self._setpoint_dirs = self._dirs * self.multirotor.max_speed_m_s  # (5, 2) m/s: hover, -x, +x, -y, +y
        self._accel = s.agent_accel.to(dtype).unsqueeze(-1)  # (N, 1)
        self._max_speed = s.agent_max_speed.to(dtype) if s.has_max_speed else None
        self._all_collide = s.collide_index.numel() == s.n_entities
        self._agents_only_collide = bool(torch.equal(s.collide_index, torch.arange(s.n_agents, device=self.device)))
        if not (self._all_collide or self._agents_only_collide):
            raise NotImplementedError("scenario collide sets other than 'agents' or 'all' are not supported")
        self._collide_size = s.entity_size.to(dtype) if self._all_collide else s.agent_size.to(dtype)
        self._self_entity = torch.arange(self.n_agents, device=self.device)
        self._swarm_index = torch.nonzero(s.swarm).squeeze(1)
        self._single_team = len(s.teams) == 1 and s.teams[0].numel() == self.n_agents
        self._fusion_name = getattr(self.fusion, "__name__", None) or type(self.fusion).__name__
        self._done = torch.zeros(n_envs, dtype=torch.bool, device=self.device)
        self._done_true = torch.ones(n_envs, dtype=torch.bool, device=self.device)
        self._terminated = torch.zeros(n_envs, dtype=torch.bool, device=self.device)  # no terminal states
        self.fixed_landmarks: Tensor | None = None
        if landmarks is not None:
            lm = torch.as_tensor(landmarks, device=self.device, dtype=dtype)
            if lm.shape != (self.n_landmarks, 2) or not torch.isfinite(lm).all():
                raise ValueError(f"landmarks must be {self.n_landmarks} finite (x, y) points for {s.name}, got shape {tuple(lm.shape)}")
            self.fixed_landmarks = lm
        self.t = 0
        # placeholder state until reset()/set_state() (no RNG draw at construction)
        self.agent_pos = torch.zeros(n_envs, self.n_agents, 2, device=self.device, dtype=dtype)
        self.landmark_pos = torch.zeros(n_envs, self.n_landmarks, 2, device=self.device, dtype=dtype)
        if self.fixed_landmarks is not None:
            self.landmark_pos = self.fixed_landmarks.expand(n_envs, -1, -1).clone()
        self.agent_vel = torch.zeros_like(self.agent_pos)
        self.malicious = torch.zeros(n_envs, self.n_agents, dtype=torch.bool, device=self.device)
        self._last_true_obs: Tensor | None = None  # true_obs of the last observation (PettingZoo reset infos)
        self._needs_reset = True

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None) -> Tensor:
        """Start new episodes in all envs. A seed reseeds the env's own generator.

        Returns:
            obs ``(B, N, obs_dim)``.

        A seed reseeds both RNGs: ``generator`` with ``seed`` (initial states) and
        ``comm_generator`` with ``comm_seed(seed)`` (liars, noise, attacks), so clean and
        attacked runs with the same seed start every episode from the same states.
        """
        if seed is not None:
            seed = int(seed)
            self.generator.manual_seed(seed)
            self.comm_generator.manual_seed(comm_seed(seed))
        agent_pos, landmark_pos = self.scenario.sample_state(self.n_envs, self.generator, self.dtype)
        if self.fixed_landmarks is not None:  # same draws either way, so seeds give the same agents
            landmark_pos = self.fixed_landmarks.expand(self.n_envs, -1, -1)
        return self.set_state(agent_pos, None, landmark_pos)

    def set_state(self, agent_pos: Tensor, agent_vel: Tensor | None = None, landmark_pos: Tensor | None = None) -> Tensor:
        """Start new episodes from a given state (t = 0); liars are redrawn.

        Args:
            agent_pos: ``(B, N, 2)``; agent_vel: ``(B, N, 2)`` or None (zeros);
            landmark_pos: ``(B, L, 2)`` or None (keep the current landmarks).
        Returns:
            obs ``(B, N, obs_dim)``.
        """
        B, N, L = self.n_envs, self.n_agents, self.n_landmarks
        kw = dict(device=self.device, dtype=self.dtype)
        agent_pos = torch.as_tensor(agent_pos, **kw)
        if agent_pos.shape != (B, N, 2):
            raise ValueError(f"agent_pos must be (B, N, 2)={(B, N, 2)}, got {tuple(agent_pos.shape)}")
        agent_vel = torch.zeros_like(agent_pos) if agent_vel is None else torch.as_tensor(agent_vel, **kw)
        if agent_vel.shape != (B, N, 2):
            raise ValueError(f"agent_vel must be (B, N, 2)={(B, N, 2)}, got {tuple(agent_vel.shape)}")
        if landmark_pos is not None:
            landmark_pos = torch.as_tensor(landmark_pos, **kw)
            if landmark_pos.shape != (B, L, 2):
                raise ValueError(f"landmark_pos must be (B, L, 2)={(B, L, 2)}, got {tuple(landmark_pos.shape)}")
            # a fresh contiguous copy: empty (L = 0) numpy arrays come with strides view_as_complex rejects
            self.landmark_pos = torch.empty((B, L, 2), **kw).copy_(landmark_pos)
        for name, x in (("agent_pos", agent_pos), ("agent_vel", agent_vel), ("landmark_pos", self.landmark_pos)):
            if not torch.isfinite(x).all():
                raise ValueError(f"{name} contains NaN or inf")
        self.agent_pos = agent_pos.contiguous().clone()
        self.agent_vel = agent_vel.contiguous().clone()
        self.t = 0
        if self.attack is not None:
            self.malicious = sample_malicious(self.attack, B, N, self._swarm_index, self.comm_generator, self.device)
        reset = getattr(self.fusion, "reset", None)
        if callable(reset):
            reset(None)
        self._needs_reset = False
        obs, self._last_true_obs = self._observe()
        return obs

    def step(self, actions: Tensor | np.ndarray) -> tuple[Tensor, Tensor, Tensor, dict[str, Any]]:
        """Advance all envs by one step.

        Args:
            actions: ``(B, N)`` int in ``[0, 5)`` (no-op, -x, +x, -y, +y), or
                ``(B, N, 5)`` float (clipped to [0, 1]) when ``continuous_actions``.
                Multirotor dynamics: ``(B, N, 2)`` float velocity setpoints in m/s
                (x = east, y = north; clipped to ``[action_low, action_high]``) when
                ``continuous_actions``, else ``(B, N)`` int: hover, then full speed -x, +x,
                -y, +y.
        Returns:
            obs ``(B, N, obs_dim)``, reward ``(B, N)``, done ``(B,)`` bool (all True at
            ``max_cycles``; then call :meth:`reset`), info (see :func:`make_env`).
            ``done`` is a time-limit *truncation* (PettingZoo's ``truncations``): these
            scenarios have no terminal states, so ``info["terminated"]`` is always False
            and learners must bootstrap through ``done`` from the returned ``obs``.
        """
        if self._needs_reset:
            raise RuntimeError("episode is over (or never started): call reset() before step()")
        s = self.scenario
        setpoint = None
        if self.multirotor is not None:
            setpoint = self._setpoint(actions)  # (B, N, 2) m/s
            scale = self.multirotor.world_scale_m
            pos_m, vel_m = velocity_loop(self.agent_pos * scale, self.agent_vel * scale, setpoint, self.multirotor)
            self.agent_pos, self.agent_vel = pos_m / scale, vel_m / scale
        else:
            u = self._action_force(actions)  # (B, N, 2)
            if self._all_collide:
                ent = torch.cat([self.agent_pos, self.landmark_pos], dim=1)
                f = contact_forces(ent, self._collide_size)[:, : self.n_agents]
            else:
                f = contact_forces(self.agent_pos, self._collide_size)
            self.agent_pos, self.agent_vel = integrate(self.agent_pos, self.agent_vel, u + f, max_speed=self._max_speed)
        self.t += 1
        reward, collisions, extras = s.reward(self.agent_pos, self.landmark_pos)
        obs, true_obs = self._observe()
        self._last_true_obs = true_obs
        if self.t >= self.max_cycles:
            done = self._done_true
            self._needs_reset = True
        else:
            done = self._done
        info: dict[str, Any] = {
            "malicious": self.malicious.clone(),  # a copy: callers may not write the env's liar mask
            "attack": self.attack,
            "true_obs": true_obs,
            "collisions": collisions,
            "terminated": self._terminated.clone(),
            "t": self.t,
            **extras,
        }
        if self._last_seen is not None:
            info["sensed"] = self._last_seen  # (B, N, E) bool: who perceived what at this observation

        if setpoint is not None:
            info["setpoint_m_s"] = setpoint
        return obs, reward, done.clone(), info

    # ------------------------------------------------------------ internals
    def _setpoint(self, actions: Tensor | np.ndarray) -> Tensor:
        """Multirotor actions -> velocity setpoints ``(B, N, 2)`` m/s (x = east, y = north)."""
        a = torch.as_tensor(actions, device=self.device)
        B, N = self.n_envs, self.n_agents
        if self.continuous_actions:
            if a.shape != (B, N, 2) or not a.is_floating_point():
                raise ValueError(f"multirotor continuous actions must be float (B, N, 2)={(B, N, 2)} velocity setpoints in m/s, "
                                 f"got {a.dtype} {tuple(a.shape)}")
            if torch.isnan(a).any():
                raise ValueError("continuous actions contain NaN")
            return a.to(self.dtype).clamp(self.action_low, self.action_high)
        if a.shape != (B, N) or a.is_floating_point() or a.dtype == torch.bool:
            raise ValueError(f"discrete actions must be int (B, N)={(B, N)}, got {a.dtype} {tuple(a.shape)}")
        if ((a < 0) | (a >= 5)).any():
            raise ValueError(f"discrete actions must be in [0, 5), got min {int(a.min())}, max {int(a.max())}")
        return self._setpoint_dirs[a.long()]

    def _action_force(self, actions: Tensor | np.ndarray) -> Tensor:
        a = torch.as_tensor(actions, device=self.device)
        B, N = self.n_envs, self.n_agents
        if self.continuous_actions:
            if a.shape != (B, N, 5) or not a.is_floating_point():
                raise ValueError(f"continuous actions must be float (B, N, 5)={(B, N, 5)}, got {a.dtype} {tuple(a.shape)}")
            if torch.isnan(a).any():
                raise ValueError("continuous actions contain NaN")
            a = a.to(self.dtype).clamp(0.0, 1.0)
            u = torch.stack([a[..., 2] - a[..., 1], a[..., 4] - a[..., 3]], dim=-1)
        else:
            if a.shape != (B, N) or a.is_floating_point() or a.dtype == torch.bool:
                raise ValueError(f"discrete actions must be int (B, N)={(B, N)}, got {a.dtype} {tuple(a.shape)}")
            if ((a < 0) | (a >= 5)).any():
                raise ValueError(f"discrete actions must be in [0, 5), got min {int(a.min())}, max {int(a.max())}")
            u = self._dirs[a.long()]  # uint8 would index as a boolean mask
        return u * self._accel

    def _observe(self) -> tuple[Tensor, Tensor]:
        """``(obs, true_obs)``, each ``(B, N, obs_dim)``; the same tensor when comm is off."""
        s = self.scenario
        B, N = self.n_envs, self.n_agents
        true_obs = s.observation(self.agent_pos, self.agent_vel, self.landmark_pos)
        if not self.comm_active:
            return true_obs, true_obs
        ent = torch.cat([self.agent_pos, self.landmark_pos], dim=1)  # (B, E, 2)
        E = ent.shape[1]
        own = perceive(ent, N, self.sensor_noise, self.comm_generator)  # (B, N, E, 2)
        seen = None
        if self.sensing is not None:
            seen = sensing_mask(self.agent_pos, ent, self.sensing, self.comm_generator, self._self_entity)  # (B, N, E)
            # no own view: the receiver's own position (relative 0, "nothing known")
            own = torch.where(seen[..., None], own, self.agent_pos[:, :, None, :].expand_as(own))
            self._last_seen = seen
        if self._single_team:
            reports = self._attack(own, self.malicious, self._self_entity)
            est = self.fusion(own, reports, seen)
        else:
            est = torch.empty(B, N, E, 2, device=self.device, dtype=self.dtype)
            for team in s.teams:  # at most 2 teams (predators, prey); attacks and fusion act within a team
                own_t = own[:, team]
                reports_t = self._attack(own_t, self.malicious[:, team], team)
                fuse = self.fusion if bool(s.swarm[team[0]]) else self._team_fusion
                est[:, team] = fuse(own_t, reports_t, None if seen is None else seen[:, team])
        if est.shape != (B, N, E, 2):
            raise ValueError(f"fusion {self._fusion_name} returned shape {tuple(est.shape)}, expected {(B, N, E, 2)}")
        # check each distinct value once: broadcast (stride-0) dims, e.g. MeanFusion's expanded mean, are read at index 0
        distinct = est[tuple(slice(0, 1) if st == 0 else slice(None) for st in est.stride())]
        if not bool(torch.isfinite(distinct).all()):
            raise ValueError(f"fusion {self._fusion_name} returned NaN or inf estimates; observations would be corrupted")
        obs = s.observation(self.agent_pos, self.agent_vel, self.landmark_pos, est)
        return obs, true_obs

    def _attack(self, own: Tensor, malicious: Tensor, self_entity: Tensor) -> Tensor:
        """Reports ``(B, R, E, 2)`` of one team: liars' corrupted, honest ones = own perception."""
        if self.attack is None:
            return own
        return apply_attack(own, malicious, self.attack, self.comm_generator, self.t, self_entity=self_entity)


def make_env(
    name: str,
    *,
    n_envs: int = 1,
    n_agents: int | None = None,
    max_cycles: int = 25,
    continuous_actions: bool = False,
    attack: AttackConfig | None = None,
    fusion: Fusion | None = None,
    sensor_noise: float = 0.0,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    landmarks: Any = None,
    comm_generator: torch.Generator | None = None,
    sensing: SensingConfig | None = None,
    dynamics: str = "mpe",
    multirotor: MultirotorConfig | dict | None = None,
    **scenario_kwargs: Any,
) -> VecEnv:
    """Build a batched environment.

    Args:
        name: ``"cooperative_navigation"`` (mpe2 simple_spread_v3) or ``"predator_prey"``
            (mpe2 simple_tag_v3).
        n_envs: B.
        n_agents: N. Cooperative navigation: agents = landmarks (default 3). Predator-prey:
            predators + prey; sets ``num_adversaries = n_agents - num_good`` (default 3 + 1).
        max_cycles: episode length in steps (mpe2 default 25).
        continuous_actions: ``(B, N, 5)`` float actions in [0, 1] instead of ``(B, N)`` int.
        attack: who lies and how (:class:`sim.attacks.AttackConfig`); None = everyone honest.
        fusion: how receivers fuse reports (:class:`sim.comm.Fusion`); None = :class:`MeanFusion`.
            It serves the scenario's swarm team (predator-prey: the predators); other teams use
            MeanFusion.
        sensor_noise: std of Gaussian noise on every perceived position (world units).
        generator: torch RNG for the initial states (default: a fresh one), on ``device``.
        device: torch device for all tensors.
        dtype: float dtype of the state: ``torch.float32`` (default) or ``torch.float64`` (exact
            comparisons); anything else is an error.
        landmarks: optional fixed ``(L, 2)`` landmark (predator-prey: obstacle) positions used at
            every reset instead of random ones (scenario files' ``[world] landmarks``).
        comm_generator: torch RNG for liar draws, sensor noise and attack noise, on ``device``
            (default: seeded with ``comm_seed(generator.initial_seed())``). Kept apart from
            ``generator`` so an attack never changes where episodes start.
        sensing: partial sensing (:class:`sim.comm.SensingConfig`: ``radius``, ``dropout``); None or
            the default config = every agent perceives every entity. Dropout draws come from
            ``comm_generator``; under partial sensing ``info["sensed"] (B, N, E)`` says who perceived what.
        dynamics: ``"mpe"`` (mpe2's point masses, forces as actions) or ``"multirotor"``
            (velocity setpoints in m/s tracked by :func:`sim.physics.velocity_loop`).
        multirotor: the :class:`sim.physics.MultirotorConfig` (or a dict of its fields) with
            ``dynamics="multirotor"``; None = its defaults.
        **scenario_kwargs: cooperative navigation: ``local_ratio``, ``local_reward``; predator-prey:
            ``num_good``, ``num_adversaries``, ``num_obstacles``.

    Returns:
        a :class:`VecEnv`. ``info`` from ``step``: ``malicious (B, N)`` bool and ``attack`` (the
        :class:`AttackConfig` or None), both for evaluation only and never in the observations,
        ``true_obs (B, N, obs_dim)``, ``collisions (B, N)``, ``terminated (B,)`` bool (always
        False: ``done`` is a time limit, not a terminal state), ``t`` and scenario extras
        (cooperative navigation: ``occupied_landmarks``, ``min_dists``; predator-prey: ``captures``).
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {list(SCENARIOS)}")
    scen_cls, cfg_cls = SCENARIOS[name]
    known = {f for f in cfg_cls.__dataclass_fields__}
    unknown = sorted(set(scenario_kwargs) - known)
    if unknown:
        raise TypeError(f"unknown argument {unknown[0]!r} for scenario {name!r}; scenario arguments: {sorted(known - {'n_agents'})}")
    kwargs = dict(scenario_kwargs)
    if name == "cooperative_navigation":
        if n_agents is not None:
            kwargs["n_agents"] = n_agents
    elif n_agents is not None:
        if not isinstance(n_agents, int) or isinstance(n_agents, bool):
            raise ValueError(f"n_agents must be an int, got {n_agents!r}")
        num_good = kwargs.get("num_good", 1)
        n_adv = n_agents - num_good if isinstance(num_good, int) else None
        if "num_adversaries" in kwargs and kwargs["num_adversaries"] != n_adv:
            raise ValueError(f"n_agents={n_agents} != num_adversaries + num_good = {kwargs['num_adversaries']} + {num_good}")
        kwargs["num_adversaries"] = n_adv
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
    if isinstance(multirotor, dict):
        multirotor = MultirotorConfig.from_dict(multirotor)
    cfg = cfg_cls(**kwargs)
    scenario = scen_cls(cfg, device=device, dtype=dtype)
    return VecEnv(
        scenario,
        n_envs=n_envs,
        max_cycles=max_cycles,
        continuous_actions=continuous_actions,
        attack=attack,
        fusion=fusion,
        sensor_noise=sensor_noise,
        generator=generator,
        device=device,
        dtype=dtype,
        landmarks=landmarks,
        comm_generator=comm_generator,
        sensing=sensing,
        dynamics=dynamics,
        multirotor=multirotor,
    )
