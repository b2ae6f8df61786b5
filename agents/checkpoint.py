"""Policy checkpoints: what training writes and what the MAVLink bridge loads to fly.

Format (version 2; version 1 files are still read) — a ``torch.save`` of one plain
``dict`` that ``torch.load(path, weights_only=True)`` reads without any swarmguard code:

=================  ==========================================================
key                value
=================  ==========================================================
``format``         ``"swarmguard.policy"``
``version``        ``2``
``arch``           ``{"kind": "agent_mlp", "n_agents": N, "in_dim": obs_dim,
                   "out_dim": 5 or 2, "hidden": 64, "n_layers": 2,
                   "activation": "relu"}``
``actor``          the actor's tensors: ``weights.k`` ``(N, fan_in, fan_out)``
                   and ``biases.k`` ``(N, fan_out)`` for k = 0..n_layers
                   (float32); agent i's output is
                   ``h_{k+1} = relu(h_k @ weights.k[i] + biases.k[i])``, no
                   ReLU after the last layer
``actions``        ``{"kind": "discrete5"}``: argmax of the 5 outputs, 0 no-op
                   (hover), 1 −x, 2 +x, 3 −y, 4 +y; or ``{"kind":
                   "velocity_setpoint", "dim": 2, "low": −v, "high": v,
                   "units": "m/s", "frame": "x_east_y_north", "squash":
                   "tanh"}``: action = ``high * tanh(output)``, a horizontal
                   velocity setpoint (x = east, y = north)
``dynamics``       ``{"kind": "mpe"}`` (mpe2's point masses; a discrete action
                   is a force) or ``{"kind": "multirotor", "tau_s",
                   "max_accel_m_s2", "max_speed_m_s", "control_dt_s",
                   "world_scale_m"}`` (:class:`sim.physics.MultirotorConfig`:
                   the world the policy was trained in; a discrete action is
                   the setpoint ``max_speed_m_s`` x its direction)
``observation``    the observation layout: ``{"scenario", "n_agents", "dim",
                   "layout": [[name, length], ...], "units", "frame",
                   "world_scale_m"}`` (see :func:`observation_spec`)
``meta``           ``{"algo", "scenario", "defense", "attack", "malicious",
                   "seed", "agent_names", "obs_dims", "max_cycles", "dynamics",
                   "train_config", ...}`` (plain types)
=================  ==========================================================

Version 1 had ``actions = "discrete5"`` (a string) and no ``dynamics`` /
``observation``: :func:`read_checkpoint` returns such files in the version-2 shape
(``{"kind": "discrete5"}``, ``{"kind": "mpe"}``, the layout from ``meta``) with
``version`` 1 kept.

Observations are the scenario's per-agent vectors (zero-padded to ``in_dim``), built
from the *fused* peer reports, in scenario units (metres / ``world_scale_m``; velocities
units/s), x = east, y = north, as during training.

``load_policy(path_or_name)`` returns a :class:`agents.policies.Policy`; what the bridge
calls, without knowing the dynamics:

- ``policy.observation(pos_ned_m (N, 2|3), vel_ned_m_s (N, 2|3), est_ned_m (N, N + L, 2|3))
  -> obs (1, N, obs_dim)`` (an :class:`agents.policies.ObservationBuilder`: own state from
  telemetry, receiver i's fused estimate of every entity, agents first, metres NED in the
  swarm frame; batched inputs ``(B, ...)`` give ``(B, N, obs_dim)``);
- ``policy.velocity_setpoints(obs) -> (B, N, 2)`` commanded (north, east) m/s (multirotor:
  the trained action; mpe: the velocity after one mpe2 step, which needs ``world_scale_m``);
- ``policy.act(obs)``: the env's action (``(B, N)`` int64 or ``(B, N, 2)`` m/s x = east);
- ``policy.world_scale_m`` (the trained scale; None for mpe), ``policy.control_dt_s``,
  ``policy.actions``, ``policy.dynamics``, ``policy.meta``.

Shipped policies (package data in ``agents/shipped/``, each ``NAME.pt`` with its
provenance in ``NAME.json``): :func:`shipped_policies` lists them, :func:`resolve_policy`
turns a shipped name (or a path / run folder) into a checkpoint path, and
:func:`load_policy` accepts either.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import torch

from agents.networks import AgentMLP

FORMAT = "swarmguard.policy"
VERSION = 2
READABLE_VERSIONS = (1, 2)
DISCRETE5 = {"kind": "discrete5"}
MPE = {"kind": "mpe"}
SHIPPED_DIR = Path(__file__).resolve().parent / "shipped"
"""Where the shipped policies live (package data of ``agents.shipped``)."""


class CheckpointError(ValueError):
    """The file is not a readable swarmguard policy checkpoint."""


def actions_spec(actions=None, dynamics=None) -> dict[str, Any]:
    """The ``actions`` entry for a learner's ``ActionSpace`` (None = discrete5)."""
    if actions is None or not getattr(actions, "continuous", False):
        return dict(DISCRETE5)
    return {"kind": "velocity_setpoint", "dim": int(actions.dim), "low": -float(actions.high), "high": float(actions.high),
            "units": "m/s", "frame": "x_east_y_north", "squash": "tanh"}


def dynamics_spec(multirotor=None) -> dict[str, Any]:
    """The ``dynamics`` entry: ``{"kind": "mpe"}`` or the multirotor config's fields."""
    if multirotor is None:
        return dict(MPE)
    return {"kind": "multirotor", **multirotor.to_dict()}


def observation_spec(scenario: str, n_agents: int, obs_dim: int, meta: dict[str, Any] | None = None,
                     world_scale_m: float | None = None) -> dict[str, Any]:
    """The observation layout of a policy: what each of the ``obs_dim`` inputs is."""
    meta = meta or {}
    tc = meta.get("train_config") or {}
    if scenario == "cooperative_navigation":
        n = n_agents
        layout = [["self_vel", 2], ["self_pos", 2], ["landmark_rel", 2 * n], ["other_rel", 2 * (n - 1)], ["comm_zeros", 2 * (n - 1)]]
        note = ("landmark_rel[l] and other_rel[j] (others in index order, self skipped) = receiver's fused estimate minus "
                "its own true position; comm is always 0")
    elif scenario == "predator_prey":
        sp = tc.get("scenario_params") or {}
        ng, nl = int(sp.get("num_good", 1)), int(sp.get("num_obstacles", 2))
        layout = [["self_vel", 2], ["self_pos", 2], ["obstacle_rel", 2 * nl], ["other_rel", 2 * (n_agents - 1)],
                  ["prey_vel (other prey; prey rows zero-padded)", 2 * ng]]
        note = "predators first, then prey; prey observations are zero-padded to dim"
    else:
        layout, note = [["features", obs_dim]], ""
    return {"scenario": scenario, "n_agents": int(n_agents), "dim": int(obs_dim), "layout": layout,
            "units": "scenario units: metres / world_scale_m (velocities: units/s)",
            "frame": "x = east, y = north, origin = the swarm frame's origin", "world_scale_m": world_scale_m, "note": note}


def checkpoint_dict(actor: AgentMLP, meta: dict[str, Any] | None = None, *, actions=None, dynamics=None) -> dict[str, Any]:
    """The version-2 checkpoint of ``actor`` (see the module docstring); ``actions`` = the
    learner's ``ActionSpace`` (None = discrete5), ``dynamics`` = a ``MultirotorConfig`` (None = mpe)."""
    meta = dict(meta or {})
    act = actions_spec(actions)
    want_out = 5 if act["kind"] == "discrete5" else act["dim"]
    if actor.out_dim != want_out:
        raise ValueError(f"actor has {actor.out_dim} outputs but actions {act['kind']} need {want_out}")
    dyn = dynamics_spec(dynamics)
    return {
        "format": FORMAT,
        "version": VERSION,
        "arch": {"kind": "agent_mlp", **actor.arch(), "activation": "relu"},
        "actor": {k: v.detach().to("cpu", torch.float32).clone() for k, v in actor.state_dict().items()},
        "actions": act,
        "dynamics": dyn,
        "observation": observation_spec(meta.get("scenario", "cooperative_navigation"), actor.n_agents, actor.in_dim, meta,
                                        dyn.get("world_scale_m")),
        "meta": meta,
    }


def save_checkpoint(path: str | Path, learner_or_actor, meta: dict[str, Any] | None = None, *, actions=None,
                    dynamics=None) -> Path:
    """Write the actor of ``learner_or_actor`` (a learner or an AgentMLP) to ``path`` atomically.

    ``actions`` defaults to the learner's ``ActionSpace`` (an AgentMLP: discrete5);
    ``dynamics`` is the run's ``MultirotorConfig`` (None = mpe)."""
    is_actor = isinstance(learner_or_actor, AgentMLP)
    actor = learner_or_actor if is_actor else learner_or_actor.actor
    if actions is None and not is_actor:
        actions = getattr(learner_or_actor, "actions", None)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(checkpoint_dict(actor, meta, actions=actions, dynamics=dynamics), tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a checkpoint dict (a path, a run folder or a shipped name); raises
    :class:`CheckpointError` with the reason. Version-1 files come back in the version-2
    shape (see the module docstring)."""
    path = resolve_policy(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupted / not a torch file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a swarmguard policy checkpoint (format={ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    if ck.get("version") not in READABLE_VERSIONS:
        raise CheckpointError(f"{path}: checkpoint version {ck.get('version')!r}, this code reads versions {list(READABLE_VERSIONS)}")
    arch = ck.get("arch", {})
    if not isinstance(arch, dict) or arch.get("kind") != "agent_mlp" or arch.get("activation") != "relu":
        raise CheckpointError(f"{path}: unsupported architecture {arch!r}")
    if not isinstance(ck.get("meta", {}), dict):
        raise CheckpointError(f"{path}: meta must be a dict")
    meta = ck.setdefault("meta", {})
    if ck["version"] == 1:
        if ck.get("actions", "discrete5") != "discrete5":
            raise CheckpointError(f"{path}: version-1 actions {ck.get('actions')!r}, expected 'discrete5'")
        ck["actions"] = dict(DISCRETE5)
        ck["dynamics"] = dict(MPE)
        ck["observation"] = observation_spec(meta.get("scenario", "cooperative_navigation"), arch.get("n_agents", 0),
                                             arch.get("in_dim", 0), meta, None)
    _check_v2(path, ck)
    return ck


def _check_v2(path: Path, ck: dict[str, Any]) -> None:
    arch, act, dyn = ck["arch"], ck.get("actions"), ck.get("dynamics")
    if not isinstance(act, dict) or act.get("kind") not in ("discrete5", "velocity_setpoint"):
        raise CheckpointError(f"{path}: unsupported actions {act!r} (discrete5 or velocity_setpoint)")
    if act["kind"] == "discrete5" and arch.get("out_dim") != 5:
        raise CheckpointError(f"{path}: discrete5 actions need out_dim 5, arch has {arch.get('out_dim')!r}")
    if act["kind"] == "velocity_setpoint":
        high = act.get("high")
        if act.get("dim") != arch.get("out_dim") or act.get("squash") != "tanh" or act.get("units") != "m/s":
            raise CheckpointError(f"{path}: velocity_setpoint actions {act!r} do not match arch out_dim {arch.get('out_dim')!r}")
        if isinstance(high, bool) or not isinstance(high, (int, float)) or not math.isfinite(high) or high <= 0 or act.get("low") != -high:
            raise CheckpointError(f"{path}: velocity_setpoint bounds must be finite and symmetric, got {act!r}")
    if not isinstance(dyn, dict) or dyn.get("kind") not in ("mpe", "multirotor"):
        raise CheckpointError(f"{path}: unsupported dynamics {dyn!r} (mpe or multirotor)")
    if dyn["kind"] == "multirotor":
        from sim.physics import MultirotorConfig

        try:
            MultirotorConfig.from_dict({k: v for k, v in dyn.items() if k != "kind"})
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: bad multirotor dynamics: {exc}") from None
    elif act["kind"] == "velocity_setpoint":
        raise CheckpointError(f"{path}: velocity_setpoint actions need multirotor dynamics")


def shipped_policies() -> list[dict[str, Any]]:
    """The shipped policies: ``[{"name", "path", "sidecar": provenance dict}, ...]`` sorted by name."""
    out = []
    for side in sorted(SHIPPED_DIR.glob("*.json")):
        try:
            info = json.loads(side.read_text())
        except (OSError, ValueError):
            continue
        pt = side.with_suffix(".pt")
        if pt.is_file():
            out.append({"name": side.stem, "path": pt, "sidecar": info})
    return out


def shipped_names() -> list[str]:
    return [p["name"] for p in shipped_policies()]


def resolve_policy(name_or_path: str | Path) -> Path:
    """A checkpoint file from a path, a run folder (its ``checkpoints/policy.pt``) or a shipped
    policy's name (``shipped_names()``, e.g. ``"coop_nav_n5"``). An existing path wins over a
    shipped name. A shipped file whose SHA-256 differs from its sidecar's is an error."""
    path = Path(name_or_path)
    if path.is_dir():
        run_ck = path / "checkpoints" / "policy.pt"
        if not run_ck.is_file():
            raise CheckpointError(f"no checkpoint at {run_ck}")
        return run_ck
    if path.is_file():
        return path
    name = str(name_or_path)
    side = SHIPPED_DIR / f"{name}.json"
    if "/" not in name and side.is_file() and side.with_suffix(".pt").is_file():
        pt = side.with_suffix(".pt")
        want = json.loads(side.read_text()).get("sha256")
        if want is not None and hashlib.sha256(pt.read_bytes()).hexdigest() != want:
            raise CheckpointError(f"shipped policy {name!r}: {pt} does not match the SHA-256 in {side.name}")
        return pt
    names = shipped_names()
    raise CheckpointError(f"no checkpoint at {path} and no shipped policy named {name!r} (shipped: {', '.join(names) or 'none'})")


def actor_from_checkpoint(ck: dict[str, Any], device: str | torch.device = "cpu") -> AgentMLP:
    arch = ck["arch"]
    net = AgentMLP(arch["n_agents"], arch["in_dim"], arch["out_dim"], hidden=arch["hidden"], n_layers=arch["n_layers"])
    try:
        net.load_state_dict(ck["actor"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint tensors do not match its arch {arch}: {exc}") from None
    return net.to(device).requires_grad_(False).eval()


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """Load a policy from a checkpoint file, a run folder (its final ``policy.pt``) or a shipped
    name (:func:`shipped_names`).

    Returns an :class:`agents.policies.Policy` (API in the module docstring).
    """
    from agents.policies import Policy

    ck = read_checkpoint(path)
    return Policy(actor_from_checkpoint(ck, device), meta=ck.get("meta", {}), actions=ck["actions"],
                  dynamics=ck["dynamics"], observation=ck["observation"], source=str(path), version=ck["version"])
