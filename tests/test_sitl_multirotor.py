"""The SITL's horizontal dynamics are the batched sim's multirotor dynamics (``sim.physics.velocity_loop``): the same
initial state and setpoint sequence give the same trajectory in ``sim.make_env(dynamics="multirotor")`` and in the
SITL swarm's physics step (``SitlConfig.multirotor``), within float tolerance."""

import numpy as np
import pytest
import torch

import sim
from sim.physics import MultirotorConfig
from sim.sitl import SitlConfig, Swarm
from sim.sitl.dynamics import multirotor_step

MR = MultirotorConfig()


def _env_trajectory(p0, setpoints):
    """Batched multirotor env, one agent per vehicle: positions (T + 1, N, 2) in metres, (east, north)."""
    n = p0.shape[0]
    env = sim.make_env("cooperative_navigation", n_envs=1, n_agents=n, dynamics="multirotor", continuous_actions=True,
                       generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    env.reset()
    env.set_state(torch.as_tensor(p0 / MR.world_scale_m)[None])
    out = [env.agent_pos[0].numpy().copy() * MR.world_scale_m]
    for sp in setpoints:
        env.step(torch.as_tensor(sp)[None])
        out.append(env.agent_pos[0].numpy().copy() * MR.world_scale_m)
    return np.stack(out)


@pytest.mark.parametrize("physics_dt_s", [0.02, 0.1])
def test_the_sitl_physics_step_flies_the_batched_envs_trajectory(physics_dt_s):
    """Vehicles in the air, armed, far apart: SITL steps of ``physics_dt_s`` with a setpoint held for each control
    period (0.1 s) trace the env's trajectory (the setpoints in NED = the env's (east, north) swapped)."""
    rng = np.random.default_rng(3)
    n, T = 4, 20  # (within the env's max_cycles)
    p0_en = rng.uniform(-30, 30, size=(n, 2)) + np.arange(n)[:, None] * 100.0  # (east, north) m, far apart
    sps_en = rng.uniform(-7, 7, size=(T, n, 2)).clip(-MR.max_speed_m_s, MR.max_speed_m_s)  # the env's action box
    want = _env_trajectory(p0_en, sps_en)
    cfg = SitlConfig(n_vehicles=n, multirotor=MR, physics_dt_s=physics_dt_s)
    pos = torch.zeros(n, 3, dtype=torch.float64)
    pos[:, 0], pos[:, 1], pos[:, 2] = torch.as_tensor(p0_en[:, 1]), torch.as_tensor(p0_en[:, 0]), -5.0
    vel = torch.zeros_like(pos)
    armed = torch.ones(n, dtype=torch.bool)
    damping = 1.0 - (1.0 - cfg.damping) ** (cfg.physics_dt_s / sim.physics.DT)
    kw = dict(dt=physics_dt_s, damping=damping, max_speed=cfg.max_speed_m_s, max_accel=cfg.max_accel_m_s2, mass=cfg.mass_kg,
              radius=cfg.vehicle_radius_m, contact_force=cfg.contact_force, contact_margin=cfg.contact_margin_m, loop=cfg.multirotor)
    got = [p0_en]
    k = round(MR.control_dt_s / physics_dt_s)
    for sp in sps_en:
        v_cmd = torch.zeros(n, 3, dtype=torch.float64)
        v_cmd[:, 0], v_cmd[:, 1] = torch.as_tensor(sp[:, 1]), torch.as_tensor(sp[:, 0])
        for _ in range(k):
            pos, vel, _ = multirotor_step(pos, vel, v_cmd, armed, **kw)
        got.append(pos[:, [1, 0]].numpy().copy())
    np.testing.assert_allclose(np.stack(got), want, atol=1e-6)
    assert np.abs(want[-1] - want[0]).max() > 1.0  # they did move (metres)


def test_sitl_config_multirotor_is_typed_and_reaches_the_swarm():
    with pytest.raises(ValueError, match="SitlConfig.multirotor"):
        SitlConfig(multirotor={"tau_s": 0.5})
    sw = Swarm(SitlConfig(n_vehicles=2, multirotor=MR))
    assert sw.cfg.multirotor is MR
