"""Export a policy's actor alone for a companion computer: ``export_policy(name_or_path, out, fmt)``.

Formats:

- ``torchscript``: a ``torch.jit.script`` module (``torch.jit.load(path)``, no swarmguard code);
- ``onnx``: an ONNX graph (opset 18) written by ``torch.onnx.export`` (needs the ``onnx`` and
  ``onnxscript`` packages: ``pip install 'swarmguard[onnx]'``).

The exported function is :meth:`agents.policies.Policy.act`: ``obs (B, N, obs_dim)`` float32
-> the env's action, ``(B, N, 2)`` float32 velocity setpoints in m/s (x = east, y = north;
north = ``a[..., 1]``, east = ``a[..., 0]``) for ``velocity_setpoint`` checkpoints, or
``(B, N)`` int64 discrete actions for ``discrete5`` ones. Rows with a non-finite
observation get the hover action (zero setpoint / 0), as in ``Policy.act``.

Beside the model, ``<out>.json`` records the observation layout and units, the action
kind, bounds, units and frame, the dynamics the policy was trained in, the source and
its provenance (the checkpoint's meta; a shipped policy's sidecar), and the model file's
SHA-256.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

FORMATS = ("torchscript", "onnx")

__all__ = ["FORMATS", "ExportedActor", "export_policy"]


class ExportedActor(nn.Module):
    """The actor of a :class:`agents.policies.Policy` as a self-contained module (see module docstring)."""

    def __init__(self, policy) -> None:
        super().__init__()
        sd = policy.actor.state_dict()
        n_lin = policy.actor.n_layers + 1
        for k in range(n_lin):
            self.register_buffer(f"w{k}", sd[f"weights.{k}"].detach().float().clone())
            self.register_buffer(f"b{k}", sd[f"biases.{k}"].detach().float().clone())
        self.n_lin = n_lin
        self.continuous = bool(policy.continuous)
        self.high = float(policy.action_high or 1.0)
        self.obs_dim = int(policy.obs_dim)
        self.n_agents = int(policy.n_agents)

    def _layers(self) -> list[tuple[Tensor, Tensor]]:
        return [(getattr(self, f"w{k}"), getattr(self, f"b{k}")) for k in range(self.n_lin)]

    def forward(self, obs: Tensor) -> Tensor:
        bad = ~torch.isfinite(obs).all(dim=-1)  # (B, N)
        x = torch.where(bad.unsqueeze(-1), torch.zeros_like(obs), obs)
        h = x.transpose(0, 1)  # (N, B, D)
        k = 0
        for w, b in self._layers():
            h = torch.baddbmm(b.unsqueeze(1), h, w)
            if k < self.n_lin - 1:
                h = torch.relu(h)
            k += 1
        out = h.transpose(0, 1)  # (B, N, out)
        if self.continuous:
            a = self.high * torch.tanh(out)
            return torch.where(bad.unsqueeze(-1), torch.zeros_like(a), a)
        idx = out.argmax(dim=-1)
        return torch.where(bad, torch.zeros_like(idx), idx)


class _ScriptableActor(nn.Module):
    """TorchScript form of :class:`ExportedActor` (a fixed, unrolled list of layers)."""

    def __init__(self, src: ExportedActor) -> None:
        super().__init__()
        self.layers = nn.ModuleList()
        for w, b in src._layers():
            m = nn.Module()
            m.register_buffer("w", w)
            m.register_buffer("b", b)
            self.layers.append(m)
        self.n_lin = src.n_lin
        self.continuous = src.continuous
        self.high = src.high

    def forward(self, obs: Tensor) -> Tensor:
        bad = ~torch.isfinite(obs).all(dim=-1)
        x = torch.where(bad.unsqueeze(-1), torch.zeros_like(obs), obs)
        h = x.transpose(0, 1)
        k = 0
        for layer in self.layers:
            h = torch.baddbmm(layer.b.unsqueeze(1), h, layer.w)
            if k < self.n_lin - 1:
                h = torch.relu(h)
            k += 1
        out = h.transpose(0, 1)
        if self.continuous:
            a = self.high * torch.tanh(out)
            return torch.where(bad.unsqueeze(-1), torch.zeros_like(a), a)
        idx = out.argmax(dim=-1)
        return torch.where(bad, torch.zeros_like(idx), idx)


def _sidecar(policy, fmt: str, model_path: Path, source: str) -> dict[str, Any]:
    from agents.checkpoint import SHIPPED_DIR

    shipped = None
    side = SHIPPED_DIR / f"{source}.json"
    if "/" not in source and side.is_file():
        shipped = json.loads(side.read_text())
    out_spec: dict[str, Any]
    if policy.continuous:
        out_spec = {"name": "setpoint", "shape": ["B", policy.n_agents, 2], "dtype": "float32", "units": "m/s",
                    "frame": "x = east, y = north (north = out[..., 1], east = out[..., 0])",
                    "low": -policy.action_high, "high": policy.action_high,
                    "note": "horizontal velocity setpoint; the velocity loop caps its norm at max_speed_m_s"}
    else:
        out_spec = {"name": "action", "shape": ["B", policy.n_agents], "dtype": "int64",
                    "values": "0 no-op/hover, 1 -x (west), 2 +x (east), 3 -y (south), 4 +y (north)"}
    meta = {k: v for k, v in policy.meta.items() if k != "train_config"}
    return {
        "format": fmt,
        "file": model_path.name,
        "sha256": hashlib.sha256(model_path.read_bytes()).hexdigest(),
        "input": {"name": "obs", "shape": ["B", policy.n_agents, policy.obs_dim], "dtype": "float32",
                  "observation": policy.observation_spec,
                  "note": "rows with NaN/inf get the hover action"},
        "output": out_spec,
        "actions": policy.actions,
        "dynamics": policy.dynamics,
        "provenance": {"source": source, "checkpoint_version": policy.version, "meta": meta,
                       "train_config": policy.meta.get("train_config"), "shipped": shipped},
    }


def export_policy(name_or_path: str | Path, out: str | Path, fmt: str = "torchscript") -> tuple[Path, Path]:
    """Write the actor of a checkpoint (path, run folder or shipped name) to ``out`` in format
    ``fmt`` (:data:`FORMATS`) and its sidecar to ``out`` + ``.json``; returns both paths."""
    from agents.checkpoint import load_policy

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {list(FORMATS)}, got {fmt!r}")
    policy = load_policy(name_or_path)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    module = ExportedActor(policy).eval()
    example = torch.zeros(1, policy.n_agents, policy.obs_dim)
    if fmt == "torchscript":
        scripted = torch.jit.script(_ScriptableActor(module).eval())
        scripted.save(str(out))
    else:
        try:
            import onnx  # noqa: F401
            import onnxscript  # noqa: F401
        except ImportError as exc:
            raise RuntimeError(f"--format onnx needs the onnx and onnxscript packages ({exc}); "
                               "pip install 'swarmguard[onnx]'") from None
        batch = torch.export.Dim("batch", min=1, max=65536)
        prog = torch.onnx.export(module, (example,), dynamo=True, input_names=["obs"],
                                 output_names=["setpoint" if policy.continuous else "action"],
                                 dynamic_shapes={"obs": {0: batch}}, opset_version=18, verbose=False)
        prog.save(str(out))
    side = out.with_name(out.name + ".json")
    side.write_text(json.dumps(_sidecar(policy, fmt, out, str(name_or_path)), indent=2, default=str))
    return out, side
