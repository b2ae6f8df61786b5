"""Pieces shared by the learners: the learner interface, Gumbel-softmax with an
explicit generator, Polyak averaging, guarded optimiser steps and config parsing.

Every learner acts on a team of N agents over B batched environments:
``act(obs (B, N, D), explore) -> actions (B, N) int64`` (discrete; with a continuous
:class:`ActionSpace`, ``(B, N, A)`` float in ``[-high, high]``) and
``observe(obs, actions, rewards, next_obs, dones, terminated=None) -> {metric: value}``
(the losses of any update that step triggered; empty when none ran).

``dones (B,)`` marks the last step of an episode (the caller resets next);
``terminated (B,)`` marks the steps that ended in a *terminal state*, the only
ones whose return is not bootstrapped from ``next_obs``.  ``None`` means no
terminal states, which is the case of every scenario here: their episodes end by
the time limit (``sim.VecEnv`` reports ``info["terminated"]`` all False).
Treating a time-limit end as terminal makes the value of a state depend on the
unobserved step count, and it kept every learner near the random policy at N >= 3.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

import torch
from torch import Tensor, nn

from agents.networks import AgentMLP

N_ACTIONS = 5  # mpe2 discrete: no-op, -x, +x, -y, +y


@dataclasses.dataclass(frozen=True)
class ActionSpace:
    """What a learner's actions are: ``discrete`` (``n`` choices, int64 ``(B, N)``) or
    ``continuous`` (``dim`` floats per agent in ``[-high, high]``, ``(B, N, dim)``; the
    multirotor velocity setpoints: dim 2, high = max_speed_m_s in m/s).

    Continuous actors output ``high * tanh(logits)``; their critics see ``action / high``.
    """

    kind: str = "discrete"
    """``"discrete"`` or ``"continuous"``."""
    n: int = N_ACTIONS
    """Discrete: number of actions."""
    dim: int = 2
    """Continuous: action components per agent."""
    high: float = 1.0
    """Continuous: symmetric bound of every component (env units, e.g. m/s)."""

    def __post_init__(self) -> None:
        if self.kind not in ("discrete", "continuous"):
            raise ValueError(f"ActionSpace.kind must be 'discrete' or 'continuous', got {self.kind!r}")
        if self.n < 1 or self.dim < 1:
            raise ValueError(f"ActionSpace.n and .dim must be >= 1, got {self.n}, {self.dim}")
        if not (self.high > 0 and self.high < float("inf")):
            raise ValueError(f"ActionSpace.high must be a finite number > 0, got {self.high}")

    @property
    def continuous(self) -> bool:
        return self.kind == "continuous"

    @property
    def width(self) -> int:
        """Length of the action vector a critic sees: one-hot ``n`` or ``dim``."""
        return self.dim if self.continuous else self.n


DISCRETE5 = ActionSpace()


def config_from_dict(cls: type, values: dict[str, Any] | None, *, what: str | None = None):
    """Build frozen dataclass ``cls`` from ``values``; unknown keys and wrongly
    typed values raise ``ValueError`` naming the field. Strings (from the CLI)
    are converted to the field's type."""
    values = dict(values or {})
    what = what or cls.__name__
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {unknown}; valid fields: {sorted(names)}")
    out = {}
    for key, val in values.items():
        typ = hints[key]
        out[key] = _coerce(val, typ, f"{what}.{key}")
    return cls(**out)


def _coerce(val: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin is typing.Union or origin is types.UnionType:
        if val is None and type(None) in args:
            return None
        if isinstance(val, str) and val.lower() == "none" and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(val, a, where)
            except ValueError:
                pass
        raise ValueError(f"{where}: cannot interpret {val!r} as {typ}")
    if typ is bool:
        if isinstance(val, bool):
            return val
        if isinstance(val, str) and val.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return val.lower() in ("1", "true", "yes", "on")
        raise ValueError(f"{where}: expected a bool, got {val!r}")
    if typ is int:
        if isinstance(val, bool):
            raise ValueError(f"{where}: expected an int, got {val!r}")
        if isinstance(val, int):
            return val
        if isinstance(val, float) and val.is_integer():
            return int(val)
        if isinstance(val, str):
            try:
                return int(val)
            except ValueError:
                pass
        raise ValueError(f"{where}: expected an int, got {val!r}")
    if typ is float:
        if isinstance(val, (int, float)) and not isinstance(val, bool):
            return float(val)
        if isinstance(val, str):
            try:
                return float(val)
            except ValueError:
                pass
        raise ValueError(f"{where}: expected a number, got {val!r}")
    if typ is str:
        if isinstance(val, str):
            return val
        raise ValueError(f"{where}: expected a string, got {val!r}")
    return val


def check_positive(cfg: Any, *names: str, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` naming the first field of ``cfg`` that is not > 0 (or >= 0)."""
    for n in names:
        v = getattr(cfg, n)
        if (v < 0) if allow_zero else (v <= 0):
            raise ValueError(f"{type(cfg).__name__}.{n} must be {'>= 0' if allow_zero else '> 0'}, got {v}")


def terminal_mask(terminated: Tensor | None, like: Tensor) -> Tensor:
    """``terminated`` as a ``(B,)`` bool tensor shaped like and on the device of ``like``
    (the step's ``dones``); None -> all False."""
    if terminated is None:
        return torch.zeros(like.shape, dtype=torch.bool, device=like.device)
    if not isinstance(terminated, Tensor):
        raise TypeError(f"terminated must be a torch.Tensor (B,) bool or None, got {type(terminated).__name__}")
    if tuple(terminated.shape) != tuple(like.shape):
        raise ValueError(f"terminated must have shape {tuple(like.shape)}, got {tuple(terminated.shape)}")
    return terminated.to(device=like.device, dtype=torch.bool)


def gumbel_noise(shape: torch.Size | tuple, generator: torch.Generator | None, device: torch.device) -> Tensor:
    """Standard Gumbel(0, 1) samples drawn from ``generator`` (CPU) and moved to ``device``."""
    u = torch.rand(shape, generator=generator).clamp_(1e-10, 1.0 - 1e-7)
    return (-torch.log(-torch.log(u))).to(device)


def gumbel_softmax(logits: Tensor, *, tau: float = 1.0, hard: bool = False, generator: torch.Generator | None = None) -> Tensor:
    """Differentiable sample from ``Categorical(logits)``: logits ``(..., A)`` -> ``(..., A)``.

    ``hard=True`` returns one-hot values with the soft sample's gradient
    (straight-through). Unlike ``torch.nn.functional.gumbel_softmax`` the noise
    comes from the explicit ``generator``.
    """
    y = torch.softmax((logits + gumbel_noise(logits.shape, generator, logits.device)) / tau, dim=-1)
    if not hard:
        return y
    hard_y = torch.nn.functional.one_hot(y.argmax(-1), logits.shape[-1]).to(y.dtype)
    return hard_y - y.detach() + y


def sample_actions(logits: Tensor, generator: torch.Generator | None) -> Tensor:
    """Categorical sample via the Gumbel-max trick: logits ``(..., A)`` -> ``(...)`` int64."""
    return (logits + gumbel_noise(logits.shape, generator, logits.device)).argmax(-1)


@torch.no_grad()
def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source (in place, all parameters at once)."""
    t = list(target.parameters())
    s = list(source.parameters())
    torch._foreach_lerp_(t, s, tau)


def guarded_step(opt: torch.optim.Optimizer, loss: Tensor, params: list[Tensor], max_grad_norm: float) -> bool:
    """Backpropagate ``loss`` and step ``opt`` unless the loss or gradients are
    non-finite (then the step is skipped). Returns whether it stepped."""
    return guarded_steps([(opt, loss, params)], max_grad_norm)[0]


def guarded_steps(jobs: list[tuple[torch.optim.Optimizer, Tensor, list[Tensor]]], max_grad_norm: float) -> list[bool]:
    """Several (optimizer, loss, params) steps computed from the *same* weights:
    all backward passes run before any parameter changes.  A job whose loss or
    gradient norm is non-finite is skipped. Returns which jobs stepped."""
    for opt, _, _ in jobs:
        opt.zero_grad(set_to_none=True)
    ok = [bool(torch.isfinite(loss)) for _, loss, _ in jobs]
    for (_, loss, _), good in zip(jobs, ok):
        if good:
            loss.backward()
    limit = max_grad_norm if max_grad_norm > 0 else float("inf")
    for i, (opt, _, params) in enumerate(jobs):
        if ok[i]:
            norm = torch.nn.utils.clip_grad_norm_(params, limit)
            ok[i] = bool(torch.isfinite(norm))
    for (opt, _, _), good in zip(jobs, ok):
        if good:
            opt.step()
        opt.zero_grad(set_to_none=True)
    return ok


class Learner:
    """Interface and shared bookkeeping of every learner.

    Subclasses set ``self.actor`` (an :class:`AgentMLP` from obs to action
    logits, which is what checkpoints store) and implement ``act``/``observe``.
    """

    algo: str = "?"
    supports_continuous: bool = False
    """Whether the learner can act with a continuous :class:`ActionSpace`."""
    actor: AgentMLP

    def __init__(self, n_agents: int, obs_dim: int, *, n_actions: int = N_ACTIONS, n_envs: int = 1,
                 generator: torch.Generator | None = None, device: str | torch.device = "cpu",
                 actions: ActionSpace | None = None) -> None:
        self.actions = actions if actions is not None else ActionSpace(n=n_actions)
        if not isinstance(self.actions, ActionSpace):
            raise TypeError(f"actions must be an ActionSpace, got {type(self.actions).__name__}")
        self.continuous = self.actions.continuous
        self.n_agents, self.obs_dim, self.n_envs = n_agents, obs_dim, n_envs
        self.n_actions = self.actions.width  # actor outputs per agent: logits (discrete) or components (continuous)
        self.device = torch.device(device)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.n_updates = 0
        self.skipped_updates = 0  # updates refused because of non-finite losses/gradients

    def act(self, obs: Tensor, explore: bool = True) -> Tensor:  # pragma: no cover - interface
        """obs ``(B, N, D)`` -> actions ``(B, N)`` int64 (continuous: ``(B, N, A)`` float)."""
        raise NotImplementedError

    def observe(self, obs: Tensor, actions: Tensor, rewards: Tensor, next_obs: Tensor, dones: Tensor,
                terminated: Tensor | None = None) -> dict[str, float]:  # pragma: no cover
        """Store one vector step (shapes in the module docstring); run the updates it is due."""
        raise NotImplementedError

    def end_episode(self, episode_rewards: Tensor, info: dict) -> dict[str, float]:
        """Called when the B envs finish an episode; ``episode_rewards (B, N)`` are
        the returns. Learners that adapt per episode (resilient) override it."""
        return {}

    @torch.no_grad()
    def greedy(self, obs: Tensor) -> Tensor:
        """Deterministic policy: argmax of the actor's logits, ``(B, N)`` (continuous:
        ``high * tanh(actor(obs))``, ``(B, N, A)``)."""
        out = self.actor(obs.to(self.device))
        if self.continuous:
            return self.actions.high * torch.tanh(out)
        return out.argmax(-1)
