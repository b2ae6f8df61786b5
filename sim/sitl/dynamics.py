"""The SITL vehicles' physics step: one place, batched over vehicles, no MAVLink.

:func:`multirotor_step` takes the commanded velocity of every vehicle (what the autopilot's
guidance asks for, :meth:`sim.sitl.vehicle.Swarm.guidance`) and advances positions and
velocities by one step with the project's batched point-mass physics
(:func:`sim.physics.integrate` and :func:`sim.physics.contact_forces`, the functions the batched
scenarios use). A shared multirotor velocity-loop function may replace the dead-beat loop
below; nothing else in the SITL touches the physics.

Velocity loop: the commanded velocity is limited per vehicle (horizontal, climb, descent) and to
``max_speed``; the velocity change per step is limited to ``max_accel``, and the compensation of
the integrator's damping drag (``vel * damping / dt``) is added on top, unlimited, so any
commanded speed up to ``max_speed`` is flown. Disarmed vehicles in the air fall (gravity), on
the ground nothing moves; the ground (down = 0) stops everything. Soft contact forces are
computed only when two vehicles are within contact range (beyond it they are below 1e-16 N).
"""

from __future__ import annotations

import torch
from torch import Tensor

from sim import physics

__all__ = ["limit_velocity", "multirotor_step"]

GRAVITY_M_S2 = 9.81


def limit_velocity(v_cmd: Tensor, limits: Tensor, max_speed: float) -> Tensor:
    """``v_cmd`` (N, 3) NED m/s limited to ``limits`` (N, 3) = (horizontal, climb, descent) m/s and ``max_speed``."""
    hspeed = torch.linalg.vector_norm(v_cmd[:, :2], dim=-1, keepdim=True)
    v = torch.cat([v_cmd[:, :2] * torch.clamp(limits[:, :1] / torch.clamp(hspeed, min=1e-9), max=1.0),
                   torch.maximum(torch.minimum(v_cmd[:, 2:], limits[:, 2:]), -limits[:, 1:2])], dim=-1)
    speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v * torch.clamp(max_speed / torch.clamp(speed, min=1e-9), max=1.0)


_CONTACT_RANGE_K = 40.0
"""Pairs farther apart than ``2 radius + 40 k`` (k = the softplus width) exert a contact force below
``contact_force * k * exp(-40)`` (~4e-17 N with mpe2's values): the step skips contact_forces then."""


def _any_in_contact(pos: Tensor, radius: float, margin: float) -> bool:
    """Whether any two vehicles are within contact range (``_CONTACT_RANGE_K`` softplus widths of touching)."""
    d = torch.cdist(pos, pos)
    d.fill_diagonal_(float("inf"))
    return bool((d < 2.0 * radius + _CONTACT_RANGE_K * margin).any())


def multirotor_step(pos: Tensor, vel: Tensor, v_cmd: Tensor, armed: Tensor, *, dt: float, damping: float, max_speed: float,
                    max_accel: float, mass: float, radius: float, contact_force: float, contact_margin: float) -> tuple[Tensor, Tensor, Tensor]:
    """One physics step. ``pos``/``vel``/``v_cmd`` (N, 3) NED m, m/s (``v_cmd`` already limited);
    ``armed`` (N,) bool. Returns the new ``(pos, vel, accel)``, each (N, 3)."""
    dv = (v_cmd - vel) / dt
    dnorm = torch.linalg.vector_norm(dv, dim=-1, keepdim=True)
    acc = dv * torch.clamp(max_accel / torch.clamp(dnorm, min=1e-9), max=1.0) + vel * (damping / dt)
    grounded = pos[:, 2] >= -1e-6
    gravity = torch.tensor([0.0, 0.0, GRAVITY_M_S2], dtype=pos.dtype, device=pos.device)
    # disarmed: motors off -> fall (the ground stops it); grounded & disarmed: nothing
    acc = torch.where(armed[:, None], acc, torch.where(grounded[:, None], torch.zeros_like(acc), gravity.expand_as(acc)))
    force = acc * mass
    if pos.shape[0] > 1 and _any_in_contact(pos, radius, contact_margin):
        force = force + physics.contact_forces(pos, radius, True, contact_force=contact_force, contact_margin=contact_margin)
    new_pos, new_vel = physics.integrate(pos, vel, force, mass=mass, damping=damping, dt=dt, max_speed=max_speed)
    below = new_pos[:, 2] > 0.0
    new_pos[:, 2] = torch.clamp(new_pos[:, 2], max=0.0)
    new_vel[:, 2] = torch.where(below, torch.clamp(new_vel[:, 2], max=0.0), new_vel[:, 2])
    new_vel = torch.where((~armed & (new_pos[:, 2] >= 0.0))[:, None], torch.zeros_like(new_vel), new_vel)
    return new_pos, new_vel, (new_vel - vel) / dt
