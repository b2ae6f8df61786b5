"""Multirotor dynamics: sim.physics.velocity_loop against closed-form trajectories, its
invariants, and the batched env in dynamics="multirotor" (shapes, bounds, rewards with the
mpe mode's definitions, attacks and fusion unchanged)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import sim
from sim.attacks import AttackConfig, BiasAttack
from sim.physics import MultirotorConfig, velocity_loop

F64 = torch.float64
CFG = MultirotorConfig()  # tau 0.5 s, 2.5 m/s^2, 5 m/s, 0.1 s, 10 m per unit


def _run(v0, sp, steps, dt, cfg=CFG):
    pos = torch.zeros(1, 2, dtype=F64)
    vel = torch.tensor([v0], dtype=F64)
    spt = torch.tensor([sp], dtype=F64)
    out = []
    for _ in range(steps):
        pos, vel = velocity_loop(pos, vel, spt, cfg, dt_s=dt)
        out.append((pos[0].clone(), vel[0].clone()))
    return out


def test_step_from_rest_matches_the_closed_form():
    """0 -> 5 m/s: at the acceleration limit until |error| = a tau = 1.25 m/s (t = 1.5 s), then
    exponential with tau; position is the integral of both phases."""
    a, tau, vmax = 2.5, 0.5, 5.0
    t1 = (vmax - a * tau) / a  # 1.5 s

    def exact(t):
        if t <= t1:
            return a * t * t / 2, a * t
        e = a * tau * math.exp(-(t - t1) / tau)
        x = a * t1 * t1 / 2 + vmax * (t - t1) - a * tau * tau * (1 - math.exp(-(t - t1) / tau))
        return x, vmax - e

    for k, (p, v) in enumerate(_run((0.0, 0.0), (vmax, 0.0), 40, 0.1), start=1):
        x, vx = exact(0.1 * k)
        assert abs(p[0].item() - x) < 1e-12 and abs(v[0].item() - vx) < 1e-12, (k, p, v, x, vx)
        assert p[1].item() == 0.0 and v[1].item() == 0.0


def test_small_step_is_first_order():
    """|error| below a tau: v(t) = sp (1 - exp(-t/tau)), x(t) = sp (t - tau (1 - exp(-t/tau)))."""
    sp, tau = 1.0, 0.5
    for k, (p, v) in enumerate(_run((0.0, 0.0), (0.0, sp), 30, 0.1), start=1):
        t = 0.1 * k
        assert abs(v[1].item() - sp * (1 - math.exp(-t / tau))) < 1e-12
        assert abs(p[1].item() - sp * (t - tau * (1 - math.exp(-t / tau)))) < 1e-12


def test_speed_cap_and_acceleration_limit():
    # a setpoint of 12 m/s along a diagonal is capped at 5 m/s, reached along the same line
    traj = _run((0.0, 0.0), (12 / math.sqrt(2), 12 / math.sqrt(2)), 100, 0.1)
    v_end = traj[-1][1]
    assert torch.allclose(v_end, torch.full((2,), 5 / math.sqrt(2), dtype=F64), atol=1e-6)
    prev = torch.zeros(2, dtype=F64)
    for _, v in traj:
        assert (v - prev).norm() <= 2.5 * 0.1 + 1e-12  # |dv| <= a dt
        assert v.norm() <= 5.0 + 1e-12
        prev = v
    # braking from 5 m/s to hover takes 1.5 s at 2.5 m/s^2 plus the exponential tail
    stop = _run((5.0, 0.0), (0.0, 0.0), 15, 0.1)
    assert abs(stop[-1][1][0].item() - 1.25) < 1e-12


def test_steps_compose_exactly():
    """One 0.1 s step = five 0.02 s steps = a hundred 1 ms steps (same setpoint): the batched env's
    control-rate step and a faster physics loop agree by construction."""
    g = torch.Generator().manual_seed(0)
    pos = torch.randn(64, 2, generator=g, dtype=F64) * 10
    vel = torch.randn(64, 2, generator=g, dtype=F64) * 3
    sp = torch.randn(64, 2, generator=g, dtype=F64) * 6
    one = velocity_loop(pos, vel, sp, CFG)
    for k in (5, 100):
        p, v = pos, vel
        for _ in range(k):
            p, v = velocity_loop(p, v, sp, CFG, dt_s=0.1 / k)
        assert torch.allclose(p, one[0], atol=1e-10, rtol=0) and torch.allclose(v, one[1], atol=1e-10, rtol=0), k


def test_any_batch_dims_and_3d():
    g = torch.Generator().manual_seed(1)
    pos, vel, sp = (torch.randn(3, 4, 5, 2, generator=g) for _ in range(3))
    p, v = velocity_loop(pos, vel, sp)
    assert p.shape == v.shape == (3, 4, 5, 2)
    flat = velocity_loop(pos.reshape(-1, 2), vel.reshape(-1, 2), sp.reshape(-1, 2))
    assert torch.equal(flat[0].reshape(3, 4, 5, 2), p) and torch.equal(flat[1].reshape(3, 4, 5, 2), v)
    # rotation invariant: swapping the axes (east, north) <-> (north, east) swaps the result
    q, w = velocity_loop(pos.flip(-1), vel.flip(-1), sp.flip(-1))
    assert torch.allclose(q.flip(-1), p, atol=1e-6) and torch.allclose(w.flip(-1), v, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(v=st.tuples(st.floats(-8, 8), st.floats(-8, 8)), sp=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
       dt=st.floats(1e-3, 1.0))
def test_invariants(v, sp, dt):
    vel = torch.tensor([v], dtype=F64)
    p, v1 = velocity_loop(torch.zeros(1, 2, dtype=F64), vel, torch.tensor([sp], dtype=F64), CFG, dt_s=dt)
    assert torch.isfinite(p).all() and torch.isfinite(v1).all()
    assert (v1 - vel).norm() <= CFG.max_accel_m_s2 * dt + 1e-9
    assert v1.norm() <= max(vel.norm().item(), CFG.max_speed_m_s) + 1e-9


def test_config_validation():
    with pytest.raises(ValueError, match="MultirotorConfig.tau_s"):
        MultirotorConfig(tau_s=0.0)
    with pytest.raises(ValueError, match="max_accel_m_s2"):
        MultirotorConfig(max_accel_m_s2=float("nan"))
    with pytest.raises(ValueError, match="unknown field"):
        MultirotorConfig.from_dict({"tau": 1.0})
    with pytest.raises(ValueError, match="dt_s"):
        velocity_loop(torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(1, 2), dt_s=-1.0)
    with pytest.raises(ValueError, match="same shape"):
        velocity_loop(torch.zeros(1, 2), torch.zeros(1, 3), torch.zeros(1, 2))


# ---- the env ---------------------------------------------------------------------------------


def _env(n=3, B=8, cont=True, **kw):
    return sim.make_env("cooperative_navigation", n_envs=B, n_agents=n, dynamics="multirotor", continuous_actions=cont,
                        dtype=F64, **kw)


def test_env_step_follows_velocity_loop_in_metres():
    env = _env()
    obs = env.reset(seed=0)
    assert obs.shape == (8, 3, 18) and env.action_dim == 2 and env.action_high == 5.0 and env.dt_s == 0.1
    g = torch.Generator().manual_seed(0)
    for _ in range(10):
        sp = (torch.rand(8, 3, 2, generator=g, dtype=F64) * 2 - 1) * 7  # beyond the box on purpose
        pos0, vel0 = env.agent_pos.clone(), env.agent_vel.clone()
        obs, rew, done, info = env.step(sp)
        clipped = sp.clamp(-5, 5)
        assert torch.equal(info["setpoint_m_s"], clipped)
        p, v = velocity_loop(pos0 * 10, vel0 * 10, clipped, env.multirotor)
        assert torch.allclose(env.agent_pos, p / 10, atol=1e-12) and torch.allclose(env.agent_vel, v / 10, atol=1e-12)
        assert (env.agent_vel * 10).norm(dim=-1).max() <= 5.0 + 1e-9
        # observations: own velocity (units/s) and position first, as in the mpe mode
        assert torch.allclose(obs[..., :2], env.agent_vel.float().to(obs.dtype)) and torch.allclose(obs[..., 2:4], env.agent_pos.to(obs.dtype))


def test_env_rewards_are_the_scenarios():
    """Same reward function as mpe mode: recomputed from the state with the scenario's definition."""
    for local in ("collisions", "designated"):
        env = _env(n=4, local_reward=local)
        env.reset(seed=3)
        for _ in range(5):
            _, rew, _, info = env.step(torch.zeros(8, 4, 2, dtype=F64) + 3.0)
            want, col, extras = env.scenario.reward(env.agent_pos, env.landmark_pos)
            assert torch.equal(rew, want) and torch.equal(info["collisions"], col)
            d = torch.cdist(env.landmark_pos, env.agent_pos).min(-1).values.sum(-1)
            assert torch.allclose(info["min_dists"], d)


def test_env_discrete_setpoints_and_no_contact_forces():
    env = _env(cont=False)
    env.reset(seed=1)
    # two agents on top of each other stay together with the same setpoints (no soft contacts)
    pos = torch.zeros(8, 3, 2, dtype=F64)
    pos[:, 2] = 0.5
    env.set_state(pos)
    _, _, _, info = env.step(torch.tensor([[0, 2, 4]] * 8))
    assert torch.equal(info["setpoint_m_s"][0], torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]], dtype=F64))
    assert torch.equal(env.agent_pos[:, 0], torch.zeros(8, 2, dtype=F64))  # hover in place
    assert (info["collisions"][:, 0] == 1).all()  # agent 1 still within 0.3 of agent 0
    with pytest.raises(ValueError, match=r"in \[0, 5\)"):
        env.step(torch.full((8, 3), 5))


def test_env_bad_actions_and_config():
    env = _env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(B, N, 2\)"):
        env.step(torch.zeros(8, 3, 5))
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.full((8, 3, 2), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="dynamics must be one of"):
        sim.make_env("cooperative_navigation", dynamics="quad")
    with pytest.raises(ValueError, match="needs dynamics='multirotor'"):
        sim.make_env("cooperative_navigation", multirotor=MultirotorConfig())
    with pytest.raises(ValueError, match="unknown field"):
        sim.make_env("cooperative_navigation", dynamics="multirotor", multirotor={"nope": 1})


def test_env_same_starts_attacks_and_fusion_as_mpe():
    """Starts depend only on the seed; the comm path (attack + fusion) runs unchanged on the
    multirotor state; predator-prey works too."""
    atk = AttackConfig(BiasAttack(mu=500, sigma=1000), malicious=(0,))
    mpe = sim.make_env("cooperative_navigation", n_envs=4, n_agents=3, attack=atk, dtype=F64)
    mr = _env(n=3, B=4, attack=atk)
    o1, o2 = mpe.reset(seed=5), mr.reset(seed=5)
    assert torch.equal(o1, o2)
    _, _, _, info = mr.step(torch.ones(4, 3, 2, dtype=F64))
    assert info["malicious"][:, 0].all() and not torch.equal(info["true_obs"], mr._observe()[0])
    pp = sim.make_env("predator_prey", n_envs=2, dynamics="multirotor", continuous_actions=True)
    pp.reset(seed=0)
    obs, rew, done, info = pp.step(torch.zeros(2, 4, 2))
    assert obs.shape == (2, 4, 16) and rew.shape == (2, 4)


def test_pettingzoo_multirotor_passes_api_test():
    from pettingzoo.test import parallel_api_test

    env = sim.parallel_env("cooperative_navigation", n_agents=3, dynamics="multirotor", continuous_actions=True, max_cycles=20)
    assert env.action_space("agent_0").shape == (2,) and env.action_space("agent_0").high.tolist() == [5.0, 5.0]
    parallel_api_test(env, num_cycles=30)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="must have 2 values"):
        env.step({a: [0.0] * 5 for a in env.agents})
