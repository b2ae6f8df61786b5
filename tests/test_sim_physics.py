"""sim.physics against mpe2's own World.step (float64, 1e-9)."""

import numpy as np
import pytest
import torch
from mpe2._mpe_utils.core import Agent, Landmark, World

from sim.physics import contact_forces, integrate


def _mpe_world(rng: np.random.Generator, n_agents: int, n_landmarks: int, max_speed: float | None) -> World:
    world = World()
    world.agents = [Agent() for _ in range(n_agents)]
    world.landmarks = [Landmark() for _ in range(n_landmarks)]
    for i, a in enumerate(world.agents):
        a.size = float(rng.uniform(0.05, 0.3))
        a.max_speed = max_speed if i % 2 == 0 else None
        a.silent = True
        a.state.p_pos = rng.uniform(-0.5, 0.5, 2)
        a.state.p_vel = rng.uniform(-1, 1, 2)
        a.action.u = rng.uniform(-5, 5, 2)
        a.action.c = np.zeros(0)
    for lm in world.landmarks:
        lm.size = float(rng.uniform(0.05, 0.3))
        lm.movable = False
        lm.collide = bool(rng.integers(2))
        lm.state.p_pos = rng.uniform(-0.5, 0.5, 2)
        lm.state.p_vel = np.zeros(2)
    return world


@pytest.mark.parametrize("seed", range(5))
def test_matches_mpe2_world_step(seed):
    rng = np.random.default_rng(seed)
    world = _mpe_world(rng, 6, 3, max_speed=0.7)
    ents = world.entities
    pos = torch.tensor(np.stack([e.state.p_pos for e in ents]), dtype=torch.float64)
    vel = torch.tensor(np.stack([e.state.p_vel for e in ents]), dtype=torch.float64)
    size = torch.tensor([e.size for e in ents], dtype=torch.float64)
    collide = torch.tensor([e.collide for e in ents])
    u = torch.tensor(np.stack([a.action.u for a in world.agents]), dtype=torch.float64)
    max_speed = torch.tensor([a.max_speed if a.max_speed is not None else float("inf") for a in world.agents], dtype=torch.float64)

    world.step()

    n = len(world.agents)
    f = contact_forces(pos, size, collide)[:n] + u
    new_pos, new_vel = integrate(pos[:n], vel[:n], f, max_speed=max_speed)
    exp_pos = np.stack([a.state.p_pos for a in world.agents])
    exp_vel = np.stack([a.state.p_vel for a in world.agents])
    np.testing.assert_allclose(new_pos.numpy(), exp_pos, atol=1e-9)
    np.testing.assert_allclose(new_vel.numpy(), exp_vel, atol=1e-9)
    # there were real contacts in this configuration, so the contact path was exercised
    assert contact_forces(pos, size, collide).abs().max() > 1e-3


def test_batched_leading_dims_and_no_nan_on_coincident_entities():
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(4, 3, 5, 2, generator=g)
    pos[0, 0, 1] = pos[0, 0, 0]  # two entities at the same spot
    f = contact_forces(pos, 0.1, True)
    assert f.shape == pos.shape
    assert torch.isfinite(f).all()
    # batch element equals its unbatched computation
    torch.testing.assert_close(f[2, 1], contact_forces(pos[2, 1], 0.1, True))
    # Newton's third law: total internal force is zero
    torch.testing.assert_close(f.sum(-2), torch.zeros(4, 3, 2), atol=1e-5, rtol=0)


def test_integrate_order_and_speed_clip():
    pos = torch.zeros(1, 2)
    vel = torch.tensor([[1.0, 0.0]])
    force = torch.tensor([[0.0, 10.0]])
    p, v = integrate(pos, vel, force)
    # position moved with the OLD velocity (mpe2 order)
    torch.testing.assert_close(p, torch.tensor([[0.1, 0.0]]))
    torch.testing.assert_close(v, torch.tensor([[0.75, 1.0]]))
    _, v2 = integrate(pos, vel, force, max_speed=0.5)
    torch.testing.assert_close(torch.linalg.vector_norm(v2, dim=-1), torch.tensor([0.5]))
    with pytest.raises(ValueError, match="damping"):
        integrate(pos, vel, force, damping=2.0)
    with pytest.raises(ValueError, match="same shape"):
        integrate(pos, vel, force[:, :1])


def test_3d_general_path_matches_2d_fast_path():
    # the SITL calls contact_forces with 3-D (north, east, down) positions
    g = torch.Generator().manual_seed(1)
    pos2 = torch.rand(8, 6, 2, generator=g, dtype=torch.float64) * 0.5
    size = torch.rand(6, generator=g, dtype=torch.float64) * 0.2 + 0.05
    pos3 = torch.cat([pos2, torch.zeros(8, 6, 1, dtype=torch.float64)], dim=-1)
    f2 = contact_forces(pos2, size, True)
    f3 = contact_forces(pos3, size, True)
    torch.testing.assert_close(f3[..., :2], f2, atol=1e-12, rtol=0)
    assert (f3[..., 2] == 0).all() and f2.abs().max() > 1e-3
    collide = torch.tensor([True, False, True, True, False, True])
    torch.testing.assert_close(contact_forces(pos3, size, collide)[..., :2], contact_forces(pos2, size, collide), atol=1e-12, rtol=0)
    assert (contact_forces(pos2, size, collide)[:, [1, 4]] == 0).all()
