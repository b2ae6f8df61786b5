"""Policy checkpoints: what training writes and what the MAVLink bridge loads to fly.

Format (version 1) — a ``torch.save`` of one plain ``dict`` that
``torch.load(path, weights_only=True)`` reads without any swarmguard code:

=================  ==========================================================
key                value
=================  ==========================================================
``format``         ``"swarmguard.policy"``
``version``        ``1``
``arch``           ``{"kind": "agent_mlp", "n_agents": N, "in_dim": obs_dim,
                   "out_dim": 5, "hidden": 64, "n_layers": 2,
                   "activation": "relu"}``
``actor``          the actor's tensors: ``weights.k`` ``(N, fan_in, fan_out)``
                   and ``biases.k`` ``(N, fan_out)`` for k = 0..n_layers
                   (float32); agent i's logits are
                   ``h_{k+1} = relu(h_k @ weights.k[i] + biases.k[i])``, no
                   ReLU after the last layer
``actions``        ``"discrete5"``: 0 no-op, 1 −x, 2 +x, 3 −y, 4 +y (mpe2)
``meta``           ``{"algo", "scenario", "defense", "attack", "malicious",
                   "seed", "agent_names", "obs_dims", "max_cycles",
                   "train_config", ...}`` (plain types)
=================  ==========================================================

Observations are mpe2's per-agent vectors (zero-padded to ``in_dim``), built
from the *fused* peer reports, as during training.  The deterministic policy
is ``argmax`` of the logits.

``load_policy(path)`` returns a :class:`agents.policies.Policy` whose
``act(obs (B, N, obs_dim)) -> actions (B, N)`` is what the bridge calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from agents.networks import AgentMLP

FORMAT = "swarmguard.policy"
VERSION = 1


class CheckpointError(ValueError):
    """The file is not a readable swarmguard policy checkpoint."""


def checkpoint_dict(actor: AgentMLP, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """The version-1 checkpoint of ``actor`` (see the module docstring)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "arch": {"kind": "agent_mlp", **actor.arch(), "activation": "relu"},
        "actor": {k: v.detach().to("cpu", torch.float32).clone() for k, v in actor.state_dict().items()},
        "actions": "discrete5",
        "meta": dict(meta or {}),
    }


def save_checkpoint(path: str | Path, learner_or_actor, meta: dict[str, Any] | None = None) -> Path:
    """Write the actor of ``learner_or_actor`` (a learner or an AgentMLP) to ``path`` atomically."""
    actor = learner_or_actor if isinstance(learner_or_actor, AgentMLP) else learner_or_actor.actor
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(checkpoint_dict(actor, meta), tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a checkpoint dict; raises :class:`CheckpointError` with the reason."""
    path = Path(path)
    if path.is_dir():  # a run folder
        path = path / "checkpoints" / "policy.pt"
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupted / not a torch file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a swarmguard policy checkpoint (format={ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r})")
    if ck.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {ck.get('version')!r}, this code reads version {VERSION}")
    arch = ck.get("arch", {})
    if arch.get("kind") != "agent_mlp" or arch.get("activation") != "relu":
        raise CheckpointError(f"{path}: unsupported architecture {arch!r}")
    return ck


def actor_from_checkpoint(ck: dict[str, Any], device: str | torch.device = "cpu") -> AgentMLP:
    arch = ck["arch"]
    net = AgentMLP(arch["n_agents"], arch["in_dim"], arch["out_dim"], hidden=arch["hidden"], n_layers=arch["n_layers"])
    try:
        net.load_state_dict(ck["actor"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint tensors do not match its arch {arch}: {exc}") from None
    return net.to(device).requires_grad_(False).eval()


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """Load a policy from a checkpoint file (or a run folder: its final ``policy.pt``).

    Returns an :class:`agents.policies.Policy` with ``act(obs (B, N, obs_dim)) -> (B, N)`` int64.
    """
    from agents.policies import Policy

    ck = read_checkpoint(path)
    return Policy(actor_from_checkpoint(ck, device), meta=ck.get("meta", {}))
