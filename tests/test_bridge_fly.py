"""Policy in the loop: observations exactly as the batched env builds them, mpe2 action velocities,
greedy assignment, command retries, and real flights (ArduPilot over TCP with the scripted policy;
PX4 over UDP with a briefly trained checkpoint from agents.train)."""

import asyncio

import numpy as np
import pytest
import torch

import sim
from agents.train import TrainConfig, train
from bridge.fly import CheckpointPolicy, FlightController, FlyConfig, ScriptedPolicy, greedy_assignment
from bridge.gateway import CycleResult, Edge, Gateway, GatewayConfig
from bridge.links import dialect
from sim.sitl import SitlConfig, SitlThread

m = dialect()
HOME = SitlConfig()
ORIGIN = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)
SCALE = 10.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real, briefly trained checkpoint: A2C on cooperative navigation, N = 2, 512 episodes in 64 envs
    (~10 s). Measured on 256 random starts of the batched env: the landmarks' summed nearest-agent
    distance goes 1.54 -> 1.01 in 40 greedy steps, lower in 80 % of them."""
    out = tmp_path_factory.mktemp("ckpt")
    cfg = TrainConfig(scenario="cooperative_navigation", algo="a2c", agents=2, episodes=512, n_envs=64, seed=0,
                      out_dir=str(out), run_name="a2c", progress=False, checkpoint_every=0, algo_params={"lr": 0.01})
    return train(cfg) / "checkpoints" / "policy.pt"


def _cycle_from_state(agent_pos, agent_vel, landmark_pos, alt=2.5):
    """A fused cycle whose estimates are the true state (scenario units -> NED metres)."""
    n = agent_pos.shape[0]
    ned = lambda xy: np.stack([xy[:, 1] * SCALE, xy[:, 0] * SCALE, np.full(len(xy), -alt)], -1)  # noqa: E731
    ents = np.concatenate([ned(agent_pos), ned(landmark_pos)])
    fused = np.broadcast_to(ents, (n, *ents.shape)).copy()
    pos = ned(agent_pos)
    vel = np.stack([agent_vel[:, 1] * SCALE, agent_vel[:, 0] * SCALE, np.zeros(n)], -1)
    entities = tuple((0, s) for s in range(1, n + 1)) + tuple((1, k) for k in range(len(landmark_pos)))
    z = np.zeros(n)
    cyc = CycleResult(0.0, 0, tuple(range(1, n + 1)), entities, fused.copy(), fused, None, ents, z.astype(bool), z, z, z == 0, pos, vel)
    return cyc, pos, vel


def test_observation_and_velocity_match_the_batched_env(checkpoint):
    pol = CheckpointPolicy(str(checkpoint), FlyConfig(world_scale_m=SCALE, max_speed_m_s=1e6))
    g = torch.Generator().manual_seed(5)
    env = sim.make_env("cooperative_navigation", n_envs=1, n_agents=2, generator=g, dtype=torch.float64)
    agent_pos = torch.tensor([[[-0.6, 0.2], [0.7, -0.4]]], dtype=torch.float64)
    agent_vel = torch.tensor([[[0.3, -0.1], [-0.2, 0.5]]], dtype=torch.float64)
    lm = torch.tensor([[[0.1, 0.9], [-0.5, -0.8]]], dtype=torch.float64)
    env_obs = env.set_state(agent_pos, agent_vel, lm)
    cyc, pos, vel = _cycle_from_state(agent_pos[0].numpy(), agent_vel[0].numpy(), lm[0].numpy())
    obs = pol.observation(cyc, pos, vel)
    np.testing.assert_allclose(obs.numpy(), env_obs.numpy(), atol=1e-5)
    actions = pol.policy.act(env_obs)
    assert torch.equal(pol.policy.act(obs), actions)
    # the commanded velocity is the velocity the mpe2 step gives, in m/s (x = east, y = north)
    for a in range(5):
        env.set_state(agent_pos, agent_vel, lm)
        act = torch.full((1, 2), a, dtype=torch.int64)
        env.step(act)
        v_env = env.agent_vel[0].numpy() * SCALE  # (N, 2) east, north
        v_cmd = pol.action_velocity(act[0], vel)  # (N, 2) north, east
        np.testing.assert_allclose(v_cmd[:, [1, 0]], v_env, atol=1e-9)
    # a swarm that does not match the checkpoint hovers (NaN = no command) and is counted
    cyc3, pos3, vel3 = _cycle_from_state(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    assert np.isnan(pol.velocities(cyc3, pos3, vel3)).all() and pol.mismatches == 1


def test_greedy_assignment_batched():
    d = torch.tensor([[[1.0, 5.0, 9.0], [0.5, 4.0, 8.0], [7.0, 6.0, 0.1]],
                      [[float("nan"), 1.0, 2.0], [3.0, float("nan"), 0.2], [9.0, 9.0, 9.0]]])
    a = greedy_assignment(d)
    assert a.tolist() == [[1, 0, 2], [1, 2, 0]]
    assert greedy_assignment(torch.ones(1, 3, 2)).ne(-1).sum() == 2  # more agents than landmarks


def test_scripted_policy_heads_for_the_assigned_landmark():
    cyc, pos, vel = _cycle_from_state(np.array([[0.0, 0.0], [1.0, 1.0]]), np.zeros((2, 2)), np.array([[0.9, 1.0], [0.0, -0.3]]))
    v = ScriptedPolicy(FlyConfig(world_scale_m=SCALE, max_speed_m_s=100.0)).velocities(cyc, pos, vel)
    # vehicle 1 at (0,0) -> landmark (0,-0.3): due south 3 m; vehicle 2 -> (0.9, 1.0): 1 m west
    np.testing.assert_allclose(v, [[-3.0, 0.0], [0.0, -1.0]], atol=1e-9)


def _hb(autopilot):
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, autopilot, 0, 0, 0, 3)


def _from(msg, sysid):
    data = bytes(msg.pack(m.MAVLink(None, srcSystem=sysid, srcComponent=1)))
    from bridge.links import Decoder

    return Decoder().feed(data, datagram=True)[0]


def _deliver(ctl, msg, t):
    """As the Edge does: the gateway first (it admits roster vehicles on their HEARTBEAT), then the controller."""
    ctl.gateway.handle(msg, t)
    return ctl.handle(msg, t)


def test_only_vehicles_the_gateway_admitted_are_flown():
    ctl = FlightController(Gateway(GatewayConfig(sysids=(1,))))
    _deliver(ctl, _from(_hb(m.MAV_AUTOPILOT_PX4), 7), 0.0)  # not in the roster: never armed
    assert not ctl.vehicles and not [x for _, x in ctl.tick(0.0) if x.get_type() == "COMMAND_LONG"]
    _deliver(ctl, _from(_hb(m.MAV_AUTOPILOT_PX4), 1), 0.1)
    assert list(ctl.vehicles) == [1]


def test_commands_are_retried_until_acked_then_given_up():
    ctl = FlightController(Gateway(GatewayConfig(sysids=(1,))), cfg=FlyConfig(command_retries=3, command_timeout_s=0.5, retry_delay_s=0.2))
    _deliver(ctl, _from(_hb(m.MAV_AUTOPILOT_PX4), 1), 0.0)
    sent = [msg for _, msg in ctl.tick(0.0) if msg.get_type() == "COMMAND_LONG"]
    assert [(x.command, x.param1, x.confirmation) for x in sent] == [(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0)]
    assert not [x for _, x in ctl.tick(0.3) if x.get_type() == "COMMAND_LONG"]  # within the timeout
    resent = [x for _, x in ctl.tick(0.6) if x.get_type() == "COMMAND_LONG"]
    assert resent and resent[0].confirmation == 1
    # a rejection waits retry_delay_s, then tries again
    ctl.handle(_from(m.MAVLink_command_ack_message(m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, 255, 190), 1), 0.7)
    assert not [x for _, x in ctl.tick(0.8) if x.get_type() == "COMMAND_LONG"]
    assert [x for _, x in ctl.tick(0.95) if x.get_type() == "COMMAND_LONG"]
    ctl.tick(1.5)
    ctl.tick(2.1)
    assert ctl.phase(1) == "failed" and ctl.counters["vehicles_failed"] == 1 and ctl.counters["commands_rejected"] == 1
    # ArduPilot: GUIDED first, then arm, then takeoff with param7 = altitude above home
    ap = FlightController(Gateway(GatewayConfig(sysids=(2,))))
    _deliver(ap, _from(_hb(m.MAV_AUTOPILOT_ARDUPILOTMEGA), 2), 0.0)
    first = [x for _, x in ap.tick(0.0) if x.get_type() == "COMMAND_LONG"][0]
    assert (first.command, first.param2) == (m.MAV_CMD_DO_SET_MODE, 4.0)
    for cmd in (m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_COMPONENT_ARM_DISARM):
        ap.handle(_from(m.MAVLink_command_ack_message(cmd, m.MAV_RESULT_ACCEPTED, 0, 0, 255, 190), 2), 0.1)
    tk = [x for _, x in ap.tick(0.2) if x.get_type() == "COMMAND_LONG"][0]
    assert (tk.command, tk.param7) == (m.MAV_CMD_NAV_TAKEOFF, 2.5)


def test_lost_offboard_mode_is_reengaged():
    ctl = FlightController(Gateway(GatewayConfig(sysids=(1,))), cfg=FlyConfig(mode_grace_s=1.0))
    px4_off = (6 << 16)
    _deliver(ctl, _from(_hb(m.MAV_AUTOPILOT_PX4), 1), 0.0)
    ctl.vehicles[1].phase, ctl.vehicles[1].cmd = 7, None  # flying
    hb = lambda mode: m.MAVLink_heartbeat_message(2, m.MAV_AUTOPILOT_PX4, 1, mode, 4, 3)  # noqa: E731
    ctl.handle(_from(hb(px4_off), 1), 1.0)
    ctl.handle(_from(hb(4 << 16 | 3 << 24), 1), 2.0)  # AUTO_LOITER: the failsafe took over
    assert ctl.phase(1) == "fly"
    ctl.handle(_from(hb(4 << 16 | 3 << 24), 1), 3.1)
    assert ctl.phase(1) == "offboard" and ctl.counters["reengaged"] == 1
    out = [x for _, x in ctl.tick(3.2)]
    assert any(x.get_type() == "COMMAND_LONG" and x.command == m.MAV_CMD_DO_SET_MODE and x.param2 == 6.0 for x in out)
    assert any(x.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for x in out)  # setpoints keep streaming


def _fly(sitl_kw, policy_factory, seconds, n, lms, speedup=2.0, scale=SCALE):
    async def main():
        gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
        fcfg = FlyConfig(world_scale_m=scale, time_scale=speedup)
        ctl = FlightController(gw, policy_factory(fcfg), fcfg)
        urls = ["udpin://127.0.0.1:0"]
        edge = Edge(urls, gw, controllers=[ctl]) if sitl_kw["autopilot"] == "px4" else None
        kw = dict(sitl_kw)
        if edge is not None:
            await edge.start()
            kw.update(udp_remote_base=edge.links[0].local_port, udp_remote_stride=0, udp_local_base=0)
        else:
            kw.update(tcp_base=0)
        scfg = SitlConfig(n_vehicles=n, speedup=speedup, landmarks_ned_m=lms, **kw)
        with SitlThread(scfg) as sitl:
            if edge is None:
                edge = Edge([f"tcp://127.0.0.1:{p}" for p in sitl.ports], gw, controllers=[ctl])  # one link per vehicle
                await edge.start()
            p0 = sitl.call(lambda s: s.swarm.pos.numpy().copy())
            await asyncio.wait_for(edge.run(duration_s=seconds), seconds + 20)
            p1 = sitl.call(lambda s: s.swarm.pos.numpy().copy())
        return ctl, p0, p1

    return asyncio.run(main())


def test_ardupilot_over_tcp_scripted_policy_reaches_landmarks():
    lms = ((6.0, 2.0, -2.5), (-5.0, 4.0, -2.5), (0.0, -6.0, -2.5))
    ctl, p0, p1 = _fly({"autopilot": "ardupilot"}, ScriptedPolicy, 7.0, 3, lms)
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["fly"] * 3, ctl.counters
    lm = np.asarray(lms)
    d0 = np.linalg.norm(p0[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    d1 = np.linalg.norm(p1[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    assert d1 < 0.3 * d0, (d0, d1)


def test_px4_flies_a_trained_checkpoint(checkpoint):
    # 2 m per scenario unit: mpe2's speeds (~1-2 units/s) and accelerations (5 units/s^2) are then
    # within what the SITL multirotor does (8 m/s^2), so the policy sees the dynamics it was trained on
    lms = ((1.0, 0.6, -2.5), (-0.8, -1.2, -2.5))
    pol_box = {}

    def make(fcfg):
        pol_box["p"] = CheckpointPolicy(str(checkpoint), fcfg)
        return pol_box["p"]

    ctl, p0, p1 = _fly({"autopilot": "px4"}, make, 6.0, 2, lms, scale=2.0)
    pol = pol_box["p"]
    assert [ctl.phase(s) for s in (1, 2)] == ["fly", "fly"], ctl.counters
    assert pol.steps > 10 and pol.mismatches < 5 and pol.last_actions is not None  # only the first, partial cycles mismatch
    assert ctl.counters["setpoints_sent"] > 20
    # the checkpoint's actions bring the swarm nearer the landmarks (mpe2's coverage: summed nearest distance)
    lm = np.asarray(lms)
    d0 = np.linalg.norm(p0[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    d1 = np.linalg.norm(p1[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    assert d1 < 0.8 * d0, (d0, d1)  # measured 3.42 -> 1.96..2.20 m over 3 runs


@pytest.mark.slow
def test_px4_trained_checkpoint_covers_the_landmarks(tmp_path):
    """A longer training (768 A2C episodes, ~1 min): the flown policy brings the swarm nearer the landmarks."""
    cfg = TrainConfig(scenario="cooperative_navigation", algo="a2c", agents=2, episodes=768, n_envs=16, seed=0,
                      out_dir=str(tmp_path), run_name="a2c", progress=False, checkpoint_every=0)
    path = train(cfg) / "checkpoints" / "policy.pt"
    lms = ((1.0, 0.6, -2.5), (-0.8, -1.2, -2.5))
    ctl, p0, p1 = _fly({"autopilot": "px4"}, lambda f: CheckpointPolicy(str(path), f), 12.0, 2, lms, scale=2.0)
    lm = np.asarray(lms)
    d0 = np.linalg.norm(p0[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    d1 = np.linalg.norm(p1[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    assert d1 < d0, (d0, d1)
