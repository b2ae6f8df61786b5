"""Per-agent MLPs evaluated together.

Every agent owns its own weights, but the N networks are stored *stacked*
(weight ``(N, in, out)``, bias ``(N, out)``) and evaluated with one batched
``einsum`` over the agent dimension, so a forward pass for all agents costs
one kernel per layer instead of N.  :class:`LoopMLP` is the naive
one-``nn.Sequential``-per-agent equivalent, kept for the benchmark
(``bench/train_speed.py``) and for the equivalence test.

Shapes: inputs ``(..., N, in_dim)`` -> outputs ``(..., N, out_dim)``; any
number of leading batch dimensions.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class AgentMLP(nn.Module):
    """N independent MLPs ``in_dim -> hidden x n_layers (ReLU) -> out_dim``, stacked.

    Parameters are ``weight_k (N, fan_in, fan_out)`` and ``bias_k (N, fan_out)``
    for layer k = 0..n_layers; initialisation matches ``nn.Linear`` (uniform
    in ±1/sqrt(fan_in)) drawn from ``generator``.
    """

    def __init__(
        self,
        n_agents: int,
        in_dim: int,
        out_dim: int,
        *,
        hidden: int = 64,
        n_layers: int = 2,
        generator: torch.Generator | None = None,
        device: str | torch.device = "cpu",
        out_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if n_agents < 1 or in_dim < 1 or out_dim < 1 or hidden < 1 or n_layers < 0:
            raise ValueError(
                f"AgentMLP: n_agents={n_agents}, in_dim={in_dim}, out_dim={out_dim}, "
                f"hidden={hidden}, n_layers={n_layers} must be positive"
            )
        self.n_agents, self.in_dim, self.out_dim = n_agents, in_dim, out_dim
        self.hidden, self.n_layers = hidden, n_layers
        dims = [in_dim] + [hidden] * n_layers + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for k, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:])):
            bound = 1.0 / math.sqrt(fan_in)
            if k == len(dims) - 2:
                bound *= out_scale
            w = (torch.rand(n_agents, fan_in, fan_out, generator=generator) * 2 - 1) * bound
            b = (torch.rand(n_agents, fan_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w.to(device)))
            self.biases.append(nn.Parameter(b.to(device)))

    def forward(self, x: Tensor, *, shared: Tensor | None = None, shared_proj: Tensor | None = None) -> Tensor:
        """x ``(..., N, in_dim)`` -> ``(..., N, out_dim)``.

        With ``shared (..., Ds)`` — input features common to every agent's net
        (e.g. the joint observation of centralised critics) — the net's input is
        ``cat([shared, x], -1)`` with ``x (..., N, in_dim - Ds)``, but the shared
        part goes through the first layer as one GEMM for all N nets instead of
        being copied N times.  ``shared_proj`` (from :meth:`project_shared`)
        reuses an already computed first-layer product.
        """
        n = self.n_agents
        if shared is not None and shared_proj is None:
            shared_proj = self.project_shared(shared)
        ds = 0 if shared_proj is None else self.in_dim - x.shape[-1]
        if x.shape[-2] != n or x.shape[-1] != self.in_dim - ds or (shared_proj is not None and ds <= 0):
            raise ValueError(
                f"AgentMLP expects input (..., {n}, {self.in_dim}) (minus any shared features), got {tuple(x.shape)}"
            )
        lead = x.shape[:-2]
        h = x.reshape(-1, n, x.shape[-1]).transpose(0, 1)  # (N, S, in)
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if k == 0 and shared_proj is not None:
                sp = shared_proj.reshape(-1, n, shared_proj.shape[-1]).transpose(0, 1)  # (N, S, h)
                h = torch.baddbmm(sp + b.unsqueeze(1), h, w[:, ds:, :])
            else:
                h = torch.baddbmm(b.unsqueeze(1), h, w)  # (N, S, out): one batched matmul
            if k < last:
                h = torch.relu(h)
        return h.transpose(0, 1).reshape(*lead, n, self.out_dim)

    def project_shared(self, shared: Tensor) -> Tensor:
        """First-layer product of features common to all agents: ``(..., Ds)`` -> ``(..., N, h1)``
        (no bias), computed as one ``(S, Ds) @ (Ds, N*h1)`` GEMM."""
        w = self.weights[0]
        ds = shared.shape[-1]
        if ds >= self.in_dim:
            raise ValueError(f"AgentMLP.project_shared: {ds} shared features, but the input has only {self.in_dim}")
        n, h1 = self.n_agents, w.shape[-1]
        w_shared = w[:, :ds, :].permute(1, 0, 2).reshape(ds, n * h1)
        return (shared @ w_shared).reshape(*shared.shape[:-1], n, h1)

    def arch(self) -> dict:
        """The constructor arguments that define the shapes (stored in checkpoints)."""
        return {
            "n_agents": self.n_agents,
            "in_dim": self.in_dim,
            "out_dim": self.out_dim,
            "hidden": self.hidden,
            "n_layers": self.n_layers,
        }


class LoopMLP(nn.Module):
    """The naive baseline: one ``nn.Sequential`` per agent, called in a Python loop.

    Same function as :class:`AgentMLP` (``load_from`` copies its weights); used
    only to measure what the stacked version saves.
    """

    def __init__(self, n_agents: int, in_dim: int, out_dim: int, *, hidden: int = 64, n_layers: int = 2) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * n_layers + [out_dim]
        nets = []
        for _ in range(n_agents):
            layers: list[nn.Module] = []
            for k, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
                layers.append(nn.Linear(a, b))
                if k < len(dims) - 2:
                    layers.append(nn.ReLU())
            nets.append(nn.Sequential(*layers))
        self.nets = nn.ModuleList(nets)

    @torch.no_grad()
    def load_from(self, stacked: AgentMLP) -> "LoopMLP":
        for i, net in enumerate(self.nets):
            linears = [m for m in net if isinstance(m, nn.Linear)]
            for lin, w, b in zip(linears, stacked.weights, stacked.biases):
                lin.weight.copy_(w[i].T)
                lin.bias.copy_(b[i])
        return self

    def forward(self, x: Tensor) -> Tensor:
        """x ``(..., N, in_dim)`` -> ``(..., N, out_dim)``."""
        return torch.stack([net(x[..., i, :]) for i, net in enumerate(self.nets)], dim=-2)
