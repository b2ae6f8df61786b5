"""mpe2's point-mass physics, batched in torch.

Pure functions over tensors with any number of leading batch dimensions
``(*batch, M, d)`` (M entities in d = 2 dimensions). They reproduce
``mpe2._mpe_utils.core.World`` exactly: soft contact forces between colliding
entities, then per-entity integration in mpe2's order

1. ``pos += vel * dt`` (with the *old* velocity),
2. ``vel *= 1 - damping``,
3. ``vel += force / mass * dt``,
4. if ``|vel| > max_speed``: ``vel = vel / |vel| * max_speed``.

The batched environments (``sim.env``) and the SITL vehicle simulator use the
same two functions, so their motion is identical.

Defaults are mpe2's: ``DT = 0.1``, ``DAMPING = 0.25``, ``CONTACT_FORCE = 100``,
``CONTACT_MARGIN = 1e-3``, mass 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

DT = 0.1
"""Simulation time step in seconds (mpe2 ``World.dt``)."""
DAMPING = 0.25
"""Fraction of velocity lost per step (mpe2 ``World.damping``)."""
CONTACT_FORCE = 100.0
"""Soft-contact stiffness (mpe2 ``World.contact_force``)."""
CONTACT_MARGIN = 1e-3
"""Soft-contact softplus width ``k`` (mpe2 ``World.contact_margin``)."""
MASS = 1.0
"""Entity mass (mpe2 ``Entity.initial_mass``)."""

__all__ = [
    "CONTACT_FORCE",
    "CONTACT_MARGIN",
    "DAMPING",
    "DT",
    "MASS",
    "contact_forces",
    "integrate",
    "pairwise_delta",
]


def _as_entity_tensor(value: float | Tensor, like: Tensor, name: str) -> Tensor:
    """Broadcastable ``(*batch, M)`` tensor from a float or tensor, on ``like``'s device/dtype."""
    if isinstance(value, Tensor):
        return value.to(device=like.device, dtype=like.dtype)
    try:
        return torch.tensor(float(value), device=like.device, dtype=like.dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a float or a tensor, got {type(value).__name__}") from exc


def integrate(
    pos: Tensor,
    vel: Tensor,
    force: Tensor,
    *,
    mass: float | Tensor = MASS,
    damping: float = DAMPING,
    dt: float = DT,
    max_speed: float | Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """One mpe2 integration step for movable entities.

    Args:
        pos: ``(*batch, M, d)`` positions.
        vel: ``(*batch, M, d)`` velocities.
        force: ``(*batch, M, d)`` total force (action force + contact forces).
        mass: scalar or ``(*batch, M)``-broadcastable masses (> 0).
        damping: fraction of velocity lost per step, in ``[0, 1]``.
        dt: time step in seconds (> 0).
        max_speed: ``None`` (no limit), a scalar, or a ``(*batch, M)``-broadcastable
            tensor; ``inf`` entries mean "no limit" for that entity.

    Returns:
        ``(new_pos, new_vel)``, both ``(*batch, M, d)``; inputs are not modified.
    """
    if pos.shape != vel.shape or pos.shape != force.shape:
        raise ValueError(f"pos, vel and force must have the same shape, got {tuple(pos.shape)}, {tuple(vel.shape)}, {tuple(force.shape)}")
    if not 0.0 <= damping <= 1.0:
        raise ValueError(f"damping must be in [0, 1], got {damping}")
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0, got {dt}")
    new_pos = pos + vel * dt
    m = _as_entity_tensor(mass, pos, "mass")
    if m.dim() > 0:
        m = m.unsqueeze(-1)
    new_vel = vel * (1.0 - damping) + force / m * dt
    if max_speed is not None:
        ms = _as_entity_tensor(max_speed, pos, "max_speed")
        if ms.dim() > 0:
            ms = ms.unsqueeze(-1)
        speed = torch.linalg.vector_norm(new_vel, dim=-1, keepdim=True)
        # mpe2 rescales only when strictly faster than max_speed.
        scale = torch.where(speed > ms, ms / speed, torch.ones_like(speed))
        new_vel = new_vel * scale
    return new_pos, new_vel


def contact_forces(
    pos: Tensor,
    size: float | Tensor,
    collide: bool | Tensor = True,
    *,
    contact_force: float = CONTACT_FORCE,
    contact_margin: float = CONTACT_MARGIN,
) -> Tensor:
    """mpe2's soft contact force on every entity from every other colliding entity.

    For each pair ``(a, b)`` with both ``collide`` true and ``a != b``:
    ``penetration = k * logaddexp(0, -(dist - (size_a + size_b)) / k)`` and the force
    on ``a`` is ``contact_force * (pos_a - pos_b) / dist * penetration`` (``b`` gets
    the opposite). Forces on immovable entities are returned too; callers simply do
    not integrate those entities (as mpe2 does).

    Two entities at exactly the same position (``dist == 0``, where mpe2 divides by
    zero and produces NaN) exert no force on each other here.

    Args:
        pos: ``(*batch, M, d)`` positions.
        size: scalar or ``(*batch, M)``-broadcastable radii.
        collide: bool or ``(*batch, M)``-broadcastable bool mask of colliding entities.
        contact_force: stiffness (mpe2: 100).
        contact_margin: softplus width ``k`` (mpe2: 1e-3), > 0.

    Returns:
        ``(*batch, M, d)`` force on each entity.
    """
    if pos.dim() < 2:
        raise ValueError(f"pos must be (*batch, M, d), got shape {tuple(pos.shape)}")
    if not contact_margin > 0.0:
        raise ValueError(f"contact_margin must be > 0, got {contact_margin}")
    s = _as_entity_tensor(size, pos, "size")
    if s.dim() == 0:
        s = s.expand(pos.shape[:-1])
    if pos.shape[-1] == 2:
        # 2-D fast path: complex numbers make the pairwise broadcast contiguous (~10x faster on CPU)
        delta_c, dist = pairwise_delta(pos, pos)
        delta = None
    else:
        delta = pos.unsqueeze(-2) - pos.unsqueeze(-3)  # (*batch, M, M, d): pos_a - pos_b
        dist = torch.linalg.vector_norm(delta, dim=-1)  # (*batch, M, M)
    dist_min = s.unsqueeze(-1) + s.unsqueeze(-2)
    penetration = F.softplus(dist_min - dist, beta=1.0 / contact_margin, threshold=20.0)
    safe = dist > 0
    coef = torch.where(safe, contact_force * penetration / torch.where(safe, dist, torch.ones_like(dist)), torch.zeros_like(dist))
    if isinstance(collide, Tensor):
        c = collide.to(device=pos.device, dtype=torch.bool)
        pair = c.unsqueeze(-1) & c.unsqueeze(-2)
        coef = coef * pair.to(coef.dtype)
    elif not collide:
        return torch.zeros_like(pos)
    # dist == 0 on the diagonal, so self-pairs contribute nothing.
    if delta is None:
        return torch.view_as_real((coef * delta_c).sum(dim=-1))
    return (coef.unsqueeze(-1) * delta).sum(dim=-2)


def pairwise_delta(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """2-D pairwise differences and distances.

    Args:
        a: ``(*batch, M, 2)``; b: ``(*batch, K, 2)`` (float32 or float64).
    Returns:
        ``delta (*batch, M, K)`` complex (``real = a_x - b_x``, ``imag = a_y - b_y``) and
        ``dist (*batch, M, K)`` real, ``sqrt(dx^2 + dy^2)`` (mpe2's formula).
    """
    ac = torch.view_as_complex(a.contiguous())
    bc = torch.view_as_complex(b.contiguous())
    delta = ac.unsqueeze(-1) - bc.unsqueeze(-2)
    dr = torch.view_as_real(delta)
    dist = (dr[..., 0].square() + dr[..., 1].square()).sqrt()
    return delta, dist
