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

Multirotor dynamics (``dynamics="multirotor"`` in ``sim.make_env``): the action is a
horizontal velocity setpoint in m/s, tracked the way a flight controller's velocity loop
in guided/offboard mode does, by :func:`velocity_loop` with the parameters of one frozen
:class:`MultirotorConfig` (defaults from ArduCopter/PX4, sources in docs/sim.md). The
continuous-time model, per vehicle::

    v_sp' = v_sp * min(1, max_speed / |v_sp|)                      (speed cap)
    dv/dt = (v_sp' - v) / tau, its norm capped at max_accel          (first order, accel limit)
    dp/dt = v

:func:`velocity_loop` integrates it *exactly* over a step with a constant setpoint, so
stepping 0.1 s once or 0.02 s five times gives the same state (to float rounding): the
batched env (one step per 0.1 s control period) and a simulator stepping its physics
faster with the same setpoint sequence agree by construction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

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
    "MultirotorConfig",
    "contact_forces",
    "integrate",
    "pairwise_delta",
    "velocity_loop",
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


# ---- multirotor velocity loop ----------------------------------------------------------------


@dataclass(frozen=True)
class MultirotorConfig:
    """Parameters of the multirotor dynamics (velocity setpoints tracked by a flight
    controller's velocity loop). Sources of the defaults: docs/sim.md ("Multirotor dynamics").
    Bad values raise ``ValueError`` naming the field; :meth:`from_dict` rejects unknown keys."""

    tau_s: float = 0.5
    """Time constant of the first-order velocity response, s (1 / velocity P gain:
    ArduCopter PSC_NE_VEL_P = 2.0 -> 0.5 s; PX4 MPC_XY_VEL_P_ACC = 1.8 -> 0.56 s)."""
    max_accel_m_s2: float = 2.5
    """Horizontal acceleration limit, m/s^2 (ArduCopter WPNAV_ACCEL = 250 cm/s^2, which guided
    velocity control uses; PX4 MPC_ACC_HOR = 3)."""
    max_speed_m_s: float = 5.0
    """Horizontal speed cap applied to the setpoint, m/s; also the bound of the continuous
    action box (PX4 MPC_XY_CRUISE = 5; below WPNAV_SPEED = 10 and MPC_XY_VEL_MAX = 12)."""
    control_dt_s: float = 0.1
    """Control period: one env step = one setpoint held this long (the bridge's
    FlyConfig.policy_rate_hz = 10 Hz)."""
    world_scale_m: float = 10.0
    """Metres per scenario unit (the bridge's and the SITL's ``world_scale_m``): the
    scenario's positions, sizes, rewards and observations stay in scenario units."""

    def __post_init__(self) -> None:
        from sim.checks import check_number

        for f in dataclasses.fields(self):
            check_number(f"MultirotorConfig.{f.name}", getattr(self, f.name), 0.0, low_open=True)
        for name, hi in (("tau_s", 60.0), ("max_accel_m_s2", 1e3), ("max_speed_m_s", 1e3), ("control_dt_s", 60.0),
                         ("world_scale_m", 1e6)):
            check_number(f"MultirotorConfig.{name}", getattr(self, name), high=hi)

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None) -> "MultirotorConfig":
        """Build from a mapping of field values (numbers); unknown keys are a ``ValueError``."""
        values = dict(values or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"MultirotorConfig: unknown field(s) {unknown}; valid fields: {sorted(known)}")
        return cls(**values)

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def velocity_loop(
    pos: Tensor,
    vel: Tensor,
    setpoint: Tensor,
    cfg: MultirotorConfig | None = None,
    *,
    dt_s: float | None = None,
) -> tuple[Tensor, Tensor]:
    """Track a velocity setpoint for ``dt_s`` seconds, exactly (see the module docstring).

    With ``e = v_sp' - v`` (capped setpoint minus velocity) the velocity moves along the
    straight line to the setpoint: while ``|e| > max_accel * tau`` at the acceleration limit
    (``|e|`` falls at ``max_accel``), then exponentially (``|e|`` decays with ``tau``).
    Position integrates the velocity in closed form. Because the solution is exact for a
    setpoint held constant over the step, ``k`` steps of ``dt / k`` equal one step of ``dt``.
    The law is rotation invariant, so any horizontal frame works (the env passes (east,
    north), a NED simulator may pass (north, east)); ``|v|`` never exceeds
    ``max(|v_0|, max_speed)`` and ``|dv| <= max_accel * dt``.

    Args:
        pos: ``(*batch, d)`` positions, m (d = 2 for the horizontal plane).
        vel: ``(*batch, d)`` velocities, m/s.
        setpoint: ``(*batch, d)`` commanded velocities, m/s (finite; capped at ``max_speed_m_s``).
        cfg: the loop's parameters (default :class:`MultirotorConfig()`).
        dt_s: step length, s (default ``cfg.control_dt_s``), > 0.

    Returns:
        ``(new_pos, new_vel)``, both ``(*batch, d)``; inputs are not modified.
    """
    cfg = cfg or _DEFAULT_MULTIROTOR
    if pos.shape != vel.shape or pos.shape != setpoint.shape:
        raise ValueError(f"pos, vel and setpoint must have the same shape, got {tuple(pos.shape)}, {tuple(vel.shape)}, {tuple(setpoint.shape)}")
    dt = cfg.control_dt_s if dt_s is None else dt_s
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    tau, acc, vmax = cfg.tau_s, cfg.max_accel_m_s2, cfg.max_speed_m_s
    sp_norm = torch.linalg.vector_norm(setpoint, dim=-1, keepdim=True)
    sp = setpoint * torch.clamp(vmax / torch.clamp(sp_norm, min=1e-30), max=1.0)
    d0 = sp - vel
    e0 = torch.linalg.vector_norm(d0, dim=-1, keepdim=True)  # (*batch, 1)
    moving = e0 > 0
    u = torch.where(moving, d0 / torch.where(moving, e0, torch.ones_like(e0)), torch.zeros_like(d0))
    t_lin = torch.clamp(e0 / acc - tau, min=0.0, max=float(dt))  # time spent at the acceleration limit
    e_mid = e0 - acc * t_lin
    t_exp = dt - t_lin
    one_minus_decay = -torch.expm1(-t_exp / tau)
    e_end = e_mid * (1.0 - one_minus_decay)
    integral = e0 * t_lin - 0.5 * acc * t_lin * t_lin + e_mid * tau * one_minus_decay  # integral of |e| over the step
    new_vel = sp - e_end * u
    new_pos = pos + sp * dt - u * integral
    return new_pos, new_vel


_DEFAULT_MULTIROTOR = MultirotorConfig()
