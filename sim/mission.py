"""Scenario files (``mission_files/*.toml``): format, loading and validation.

TOML (read with the standard library's ``tomllib``, ``tomli`` on Python 3.10: no
extra dependency on 3.11+, comments allowed, typed values, and errors with line
numbers). Layout::

    [mission]                      # required
    name = "coop-nav N=9, paper bias attack"   # optional, free text
    description = "..."            # optional, free text
    scenario = "cooperative_navigation"        # or "predator_prey"
    n_agents = 9                   # optional; predator-prey: predators + prey
    max_cycles = 25                # optional, >= 1
    continuous_actions = false     # optional
    sensor_noise = 0.0             # optional, >= 0, world units
    seed = 0                       # optional, int >= 0: reset seed

    [scenario]                     # optional: the scenario's own arguments
    local_ratio = 0.5              # cooperative_navigation; local_reward = "collisions" | "designated"
    # num_good = 1, num_adversaries = 3, num_obstacles = 2   (predator_prey)

    [world]                        # optional
    landmarks = [[0.5, 0.5], [-0.5, 0.5], [0.0, -0.5]]   # fixed landmark / obstacle positions

    [attack]                       # optional: no table = everyone honest
    model = "bias"                 # bias | replacement | colluding | stealthy | on_off | self_position
    mu = 500.0                     # the model's fields (see sim.attacks)
    sigma = 1000.0
    malicious = [0, 1, 2]          # liar indices, or: fraction = 0.33
    # on_off: on_steps, off_steps, phase and an [attack.inner] table with its own model

Every problem raises :class:`MissionFileError` (a ``ValueError``) whose message
starts with the file and names the field, e.g.
``mission_files/x.toml: mission.n_agents must be an int >= 2, got 'nine'``.
"""

from __future__ import annotations

import dataclasses
import math
try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, packaged as tomli
    import tomli as tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.attacks import AttackConfig, attack_from_dict, check_attack_dim
from sim.scenarios import SCENARIOS

__all__ = ["Mission", "MissionFileError", "load_mission", "mission_from_dict"]

_TABLES = ("mission", "scenario", "world", "attack")
_MISSION_KEYS = ("name", "description", "scenario", "n_agents", "max_cycles", "continuous_actions", "sensor_noise", "seed")


class MissionFileError(ValueError):
    """A scenario file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Mission:
    """A validated scenario file."""

    scenario: str
    """Scenario name (``sim.make_env``'s ``name``)."""
    n_agents: int
    """Total number of agents (predator-prey: predators + prey)."""
    name: str = ""
    """Free-text title."""
    description: str = ""
    """Free-text description."""
    max_cycles: int = 25
    """Episode length in steps."""
    continuous_actions: bool = False
    """Continuous (B, N, 5) actions instead of Discrete(5)."""
    sensor_noise: float = 0.0
    """Std of the Gaussian noise on perceived positions, world units."""
    seed: int | None = None
    """Seed of the env's generators (applied by :meth:`make_env` / :meth:`parallel_env`), if any."""
    scenario_args: tuple[tuple[str, Any], ...] = ()
    """The scenario's own arguments, as (name, value) pairs."""
    landmarks: tuple[tuple[float, float], ...] | None = None
    """Fixed landmark (predator-prey: obstacle) positions, or None for random ones at each reset."""
    attack: AttackConfig | None = None
    """Who lies and how, or None."""
    source: str = ""
    """The file it came from."""

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :func:`sim.make_env` (besides ``name`` and ``n_envs``)."""
        kw: dict[str, Any] = dict(self.scenario_args)
        kw.update(
            max_cycles=self.max_cycles,
            continuous_actions=self.continuous_actions,
            sensor_noise=self.sensor_noise,
            attack=self.attack,
            landmarks=None if self.landmarks is None else [list(p) for p in self.landmarks],
        )
        if self.scenario == "cooperative_navigation":
            kw["n_agents"] = self.n_agents
        return kw

    def _seeded(self, kw: dict[str, Any]) -> dict[str, Any]:
        """The file's ``seed`` as the env's generator (unless the caller passed one)."""
        if self.seed is not None and kw.get("generator") is None:
            import torch

            kw["generator"] = torch.Generator(device=kw.get("device", "cpu")).manual_seed(self.seed)
        return kw

    def make_env(self, n_envs: int = 1, **overrides: Any):
        """``sim.make_env`` for this mission; ``overrides`` replace file values (e.g. ``fusion=``, ``device=``).

        With a ``seed`` in the file the env's generators are seeded from it, so ``reset()``
        without a seed gives the same episodes as ``reset(seed=mission.seed)``.
        """
        from sim.env import make_env

        kw = self.env_kwargs()
        kw.update(overrides)
        try:
            return make_env(self.scenario, n_envs=n_envs, **self._seeded(kw))
        except MissionFileError:
            raise
        except ValueError as exc:  # e.g. an attack that does nothing in this env: say which file
            raise _err(self.source, str(exc)) from None

    def parallel_env(self, **overrides: Any):
        """``sim.parallel_env`` for this mission; ``overrides`` replace file values; the file's ``seed`` applies."""
        from sim.pettingzoo_env import parallel_env

        kw = self.env_kwargs()
        kw.update(overrides)
        try:
            return parallel_env(self.scenario, **self._seeded(kw))
        except MissionFileError:
            raise
        except ValueError as exc:
            raise _err(self.source, str(exc)) from None


def _err(source: str, msg: str) -> MissionFileError:
    return MissionFileError(f"{source}: {msg}" if source else msg)


def _int(source: str, field: str, v: Any, lo: int) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise _err(source, f"{field} must be an int >= {lo}, got {v!r}")
    return v


def mission_from_dict(data: Mapping[str, Any], source: str = "") -> Mission:
    """Validate a parsed scenario file (see the module docstring) into a :class:`Mission`."""
    if not isinstance(data, Mapping):
        raise _err(source, "a scenario file must be a TOML table")
    for key in data:
        if key not in _TABLES:
            raise _err(source, f"{key}: unknown table (allowed: {', '.join(_TABLES)})")
        if not isinstance(data[key], Mapping):
            raise _err(source, f"{key} must be a table ([{key}])")
    if "mission" not in data:
        raise _err(source, "mission: missing required table [mission]")
    m = dict(data["mission"])
    for key in m:
        if key not in _MISSION_KEYS:
            raise _err(source, f"mission.{key}: unknown field (allowed: {', '.join(_MISSION_KEYS)})")
    scenario = m.get("scenario")
    if scenario not in SCENARIOS:
        raise _err(source, f"mission.scenario must be one of {list(SCENARIOS)}, got {scenario!r}")
    for key in ("name", "description"):
        if key in m and not isinstance(m[key], str):
            raise _err(source, f"mission.{key} must be a string, got {m[key]!r}")
    max_cycles = _int(source, "mission.max_cycles", m.get("max_cycles", 25), 1)
    cont = m.get("continuous_actions", False)
    if not isinstance(cont, bool):
        raise _err(source, f"mission.continuous_actions must be true or false, got {cont!r}")
    noise = m.get("sensor_noise", 0.0)
    if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not math.isfinite(noise) or noise < 0:
        raise _err(source, f"mission.sensor_noise must be a finite number >= 0, got {noise!r}")
    seed = m.get("seed")
    if seed is not None:
        seed = _int(source, "mission.seed", seed, 0)

    # scenario arguments, validated by the scenario's own config dataclass
    scen_cls, cfg_cls = SCENARIOS[scenario]
    args = dict(data.get("scenario", {}))
    allowed = [f.name for f in dataclasses.fields(cfg_cls) if f.name != "n_agents"]
    for key in args:
        if key not in allowed:
            raise _err(source, f"scenario.{key}: unknown field for {scenario} (allowed: {', '.join(allowed)})")
    cfg_kwargs = dict(args)
    if "n_agents" in m:
        n = _int(source, "mission.n_agents", m["n_agents"], 2)
        if scenario == "cooperative_navigation":
            cfg_kwargs["n_agents"] = n
        else:
            good = cfg_kwargs.get("num_good", 1)
            if "num_adversaries" in cfg_kwargs and isinstance(good, int) and cfg_kwargs["num_adversaries"] + good != n:
                adv = cfg_kwargs["num_adversaries"]
                raise _err(source, f"mission.n_agents = {n} but scenario.num_adversaries + num_good = {adv} + {good}")
            if isinstance(good, int):
                cfg_kwargs["num_adversaries"] = n - good
    try:
        cfg = cfg_cls(**cfg_kwargs)
    except ValueError as exc:
        field = str(exc).split(" ", 1)[0]
        prefix = "mission." if field == "n_agents" else "scenario."
        if field == "num_adversaries" and "num_adversaries" not in args:
            prefix = "mission.n_agents -> scenario."
        raise _err(source, f"{prefix}{exc}") from None
    scen = scen_cls(cfg)
    if scenario == "predator_prey" and "n_agents" in m:
        args["num_adversaries"] = cfg.num_adversaries

    # world
    world = dict(data.get("world", {}))
    for key in world:
        if key != "landmarks":
            raise _err(source, f"world.{key}: unknown field (allowed: landmarks)")
    landmarks = None
    if "landmarks" in world:
        lms = world["landmarks"]
        if not isinstance(lms, list):
            raise _err(source, f"world.landmarks must be a list of [x, y] points, got {lms!r}")
        if len(lms) != scen.n_landmarks:
            raise _err(source, f"world.landmarks has {len(lms)} points, {scenario} with these settings has {scen.n_landmarks} landmarks")
        pts = []
        for k, p in enumerate(lms):
            if (
                not isinstance(p, list)
                or len(p) != 2
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p)
            ):
                raise _err(source, f"world.landmarks[{k}] must be a finite [x, y] point, got {p!r}")
            pts.append((float(p[0]), float(p[1])))
        landmarks = tuple(pts)

    # attack
    attack = None
    if "attack" in data:
        try:
            attack = attack_from_dict(data["attack"], where="attack")
        except ValueError as exc:
            raise _err(source, str(exc)) from None
        try:
            check_attack_dim(attack, scen.dim_p, where="attack")
        except ValueError as exc:
            raise _err(source, str(exc)) from None
        if attack.malicious is not None:
            bad = [i for i in attack.malicious if i >= scen.n_agents]
            if bad:
                raise _err(source, f"attack.malicious: indices {bad} out of range for {scen.n_agents} agents")
            outside = [i for i in attack.malicious if not bool(scen.swarm[i])]
            if outside:
                swarm = [scen.agent_names[i] for i in range(scen.n_agents) if bool(scen.swarm[i])]
                raise _err(
                    source,
                    f"attack.malicious: agent {outside[0]} ({scen.agent_names[outside[0]]}) is not in the reporting "
                    f"swarm {swarm}; only the swarm's reports are attacked",
                )

    return Mission(
        scenario=scenario,
        n_agents=scen.n_agents,
        name=m.get("name", ""),
        description=m.get("description", ""),
        max_cycles=max_cycles,
        continuous_actions=cont,
        sensor_noise=float(noise),
        seed=seed,
        scenario_args=tuple(sorted(args.items())),
        landmarks=landmarks,
        attack=attack,
        source=source,
    )


def load_mission(path: str | Path) -> Mission:
    """Read and validate a scenario file; raises :class:`MissionFileError` naming the file and the field."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise _err(str(p), f"cannot read ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8-sig"))  # -sig: drop a UTF-8 byte-order mark (Windows editors)
    except UnicodeDecodeError:
        raise _err(str(p), "not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise _err(str(p), f"TOML syntax error: {exc}") from None
    return mission_from_dict(data, str(p))
