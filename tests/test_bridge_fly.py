"""Policy in the loop: observations exactly as the batched env builds them, setpoints as the policy's
``velocity_setpoints`` (multirotor: the trained action; mpe: one mpe2 step), greedy assignment,
readiness and arming retries, command retries, and flights in lock-step on simulated time over real MAVLink
bytes (ArduPilot with the scripted policy; PX4 with the shipped defended N=3 policy and its velocity loop)."""

import numpy as np
import pytest
import torch

import sim
from agents.train import TrainConfig, train
from agents.policies import greedy_assignment
from bridge.fly import CheckpointPolicy, FlightController, FlyConfig, ScriptedPolicy
from bridge.gateway import CycleResult, Gateway, GatewayConfig, StreamRequester
from bridge.links import dialect
from bridge.evaluate import LockStepLoop
from sim.sitl import SitlConfig, Swarm

# xdist (`--dist loadgroup`): this module's tests on one worker, so that its module fixture (`checkpoint`, a short training run) runs once, not on
# every worker that takes one of them
pytestmark = pytest.mark.xdist_group("bridge_fly")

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


def test_a_suspect_flies_on_the_consensus_not_on_its_own_lies():
    """A suspect's fused row blends its own (lying) claims into its view: the policies fly it on the cycle's median
    instead (flown_estimates), so it does not fly off after its lies and the honest vehicles see the swarm they
    were trained with. Honest rows are flown on their own fused estimates, unchanged."""
    from bridge.fly import flown_estimates

    agent_pos = np.array([[-0.6, 0.2], [0.7, -0.4], [0.1, 0.1]])
    lm = np.array([[0.1, 0.9], [-0.5, -0.8], [0.6, 0.6]])
    cyc, pos, vel = _cycle_from_state(agent_pos, np.zeros((3, 2)), lm)
    truth = cyc.fused.copy()
    cyc.fused[2] += 5000.0  # sysid 3 lies; its state update blended its lies into its own view
    cyc.suspects[:] = [False, False, True]
    est = flown_estimates(cyc)
    np.testing.assert_array_equal(est[:2], cyc.fused[:2])
    np.testing.assert_array_equal(est[2], cyc.reference)  # = the truth here
    np.testing.assert_array_equal(est[2], truth[2])
    cyc.reference[0] = np.nan  # no median for an entity: its fused estimate stays
    np.testing.assert_array_equal(flown_estimates(cyc)[2, 0], cyc.fused[2, 0])
    cyc.reference[0] = truth[0, 0]
    # both policies: the suspect's setpoint is the one it gets from the truth; the trained policy's honest rows too
    clean, _, _ = _cycle_from_state(agent_pos, np.zeros((3, 2)), lm)
    pol = CheckpointPolicy("coop_nav_n3", FlyConfig())
    np.testing.assert_allclose(pol.velocities(cyc, pos, vel), pol.velocities(clean, pos, vel), atol=1e-9)
    sp = ScriptedPolicy(FlyConfig(world_scale_m=SCALE, max_speed_m_s=100.0))
    v = sp.velocities(cyc, pos, vel)
    left = ({0, 1, 2} - {sp.assigned[1], sp.assigned[2]}).pop()  # the scripted suspect takes the landmark left over,
    assert sp.assigned[3] == left  # and heads for where it truly is
    np.testing.assert_allclose(v[2], (truth[2, 3 + left, :2] - pos[2, :2]) * sp.cfg.scripted_gain_1_s, atol=1e-9)
    # the scripted honest vehicles do not count on the suspect: with 4 vehicles for 3 landmarks, sysid 4 named, the
    # three honest ones take the three landmarks (unnamed, the one nearest to a landmark would take it)
    a4 = np.array([[-0.6, 0.2], [0.7, -0.4], [0.1, 0.1], [0.1, 0.85]])
    c4, p4, v4 = _cycle_from_state(a4, np.zeros((4, 2)), lm)
    sp.velocities(c4, p4, v4)
    assert 4 in sp.assigned and sorted(sp.assigned[s] for s in (1, 2, 3) if s in sp.assigned) != [0, 1, 2]
    c4.suspects[:] = [False, False, False, True]
    sp.velocities(c4, p4, v4)
    assert sorted(sp.assigned[s] for s in (1, 2, 3)) == [0, 1, 2] and 4 not in sp.assigned, sp.assigned
    # with a landmark left over, the suspect takes it (the honest ones first)
    lm4 = np.concatenate([lm, [[-0.9, 0.9]]])
    c5, p5, v5 = _cycle_from_state(a4, np.zeros((4, 2)), lm4)
    c5.suspects[:] = [False, False, False, True]
    sp.velocities(c5, p5, v5)
    honest = {sp.assigned[s] for s in (1, 2, 3)}
    assert len(honest) == 3 and {sp.assigned[4]} == {0, 1, 2, 3} - honest, sp.assigned
    cyc.suspects[:] = False  # not (yet) named: it flies on its own view, lies blended in
    assert not np.allclose(ScriptedPolicy(FlyConfig(world_scale_m=SCALE)).velocities(cyc, pos, vel)[2],
                           ScriptedPolicy(FlyConfig(world_scale_m=SCALE)).velocities(clean, pos, vel)[2])


def test_mpe_checkpoint_observation_and_velocity_match_the_batched_env(checkpoint):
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
    # the commanded velocity is the velocity the mpe2 step with the greedy action gives, in m/s (x = east, y = north)
    env.step(actions)
    v_cmd = pol.velocities(cyc, pos, vel)  # (N, 2) north, east
    np.testing.assert_allclose(v_cmd[:, [1, 0]], env.agent_vel[0].numpy() * SCALE, atol=1e-5)
    # a swarm that does not match the checkpoint hovers (NaN = no command) and is counted
    cyc3, pos3, vel3 = _cycle_from_state(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    assert np.isnan(pol.velocities(cyc3, pos3, vel3)).all() and pol.mismatches == 1


def test_shipped_policy_observation_and_setpoints_match_the_batched_multirotor_env():
    """The shipped defended N=3 policy, by name: the observation equals the multirotor env's for the same state, the
    commanded (north, east) velocity is the env's setpoint (the actor's, capped at the trained 5 m/s), vehicles and
    landmarks taken in sysid / id order whatever the cycle's row order."""
    pol = CheckpointPolicy("coop_nav_n3", FlyConfig())
    assert pol.world_scale_m == SCALE and pol.n_agents == 3
    env = sim.make_env("cooperative_navigation", n_envs=1, n_agents=3, dynamics="multirotor", continuous_actions=True,
                       generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    agent_pos = torch.tensor([[[-0.6, 0.2], [0.7, -0.4], [0.1, 0.1]]], dtype=torch.float64)
    agent_vel = torch.tensor([[[0.03, -0.01], [-0.02, 0.05], [0.0, 0.0]]], dtype=torch.float64)
    lm = torch.tensor([[[0.1, 0.9], [-0.5, -0.8], [0.8, 0.8]]], dtype=torch.float64)
    env_obs = env.set_state(agent_pos, agent_vel, lm)
    cyc, pos, vel = _cycle_from_state(agent_pos[0].numpy(), agent_vel[0].numpy(), lm[0].numpy())
    np.testing.assert_allclose(pol.observation(cyc, pos, vel).numpy(), env_obs.numpy(), atol=1e-5)
    sp_env = pol.policy.act(env_obs)[0].double()  # (N, 2) east, north m/s
    sp_env = sp_env * torch.clamp(5.0 / sp_env.norm(dim=-1, keepdim=True), max=1.0)
    np.testing.assert_allclose(pol.velocities(cyc, pos, vel)[:, [1, 0]], sp_env.numpy(), atol=1e-4)
    # rows of the cycle in another order (and landmark entities reversed): the same command per sysid
    perm = [2, 0, 1]
    ents = list(cyc.entities[:3]) + list(cyc.entities[3:])[::-1]
    cols = [cyc.entities.index(e) for e in ents]
    cyc2 = CycleResult(0.0, 0, tuple(cyc.sysids[k] for k in perm), tuple(ents), cyc.reports[perm][:, cols], cyc.fused[perm][:, cols],
                       None, cyc.reference[cols], cyc.suspects[perm], cyc.scores[perm], cyc.flags[perm], cyc.mask[perm], pos[perm], vel[perm])
    np.testing.assert_allclose(pol.velocities(cyc2, pos[perm], vel[perm]), pol.velocities(cyc, pos, vel)[perm], atol=1e-6)


def test_a_checkpoint_flown_in_other_dynamics_is_an_error():
    for kw, word in [({"world_scale_m": 2.0}, "world scale 2"), ({"policy_rate_hz": 20.0}, "policy rate 20"),
                     ({"max_speed_m_s": 3.0}, "speed limit 3")]:
        with pytest.raises(ValueError, match=f"dynamics mismatch: {word}"):
            CheckpointPolicy("coop_nav_n3", FlyConfig(**kw))
    assert CheckpointPolicy("coop_nav_n3", FlyConfig(world_scale_m=10.0, max_speed_m_s=8.0)).max_speed_m_s == 5.0


def test_greedy_assignment_batched():
    d = torch.tensor([[[1.0, 5.0, 9.0], [0.5, 4.0, 8.0], [7.0, 6.0, 0.1]],
                      [[float("nan"), 1.0, 2.0], [3.0, float("nan"), 0.2], [9.0, 9.0, 9.0]]])
    a = greedy_assignment(d)
    assert a.tolist() == [[1, 0, 2], [1, 2, 0]]
    assert greedy_assignment(torch.ones(1, 3, 2)).ne(-1).sum() == 2  # more agents than landmarks
    inf = float("inf")  # NaN and inf never match (nan_to_num alone would turn inf into the largest float)
    assert greedy_assignment(torch.tensor([[[inf, inf], [0.5, inf], [float("nan"), inf]]])).tolist() == [[-1, 0, -1]]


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


def _ready(ctl, sysid, t):
    """What a ready vehicle sends: its position after a fix and its home (at the origin)."""
    _deliver(ctl, _from(m.MAVLink_home_position_message(int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7), int(ORIGIN[2] * 1000),
                                                        0, 0, 0, [1, 0, 0, 0], 0, 0, 0), sysid), t)
    _deliver(ctl, _from(m.MAVLink_global_position_int_message(int(t * 1000), int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7),
                                                              int(ORIGIN[2] * 1000), 0, 0, 0, 0, 0), sysid), t)


def _commands(ctl, t):
    return [x for _, x in ctl.tick(t) if x.get_type() == "COMMAND_LONG"]


def test_arming_waits_for_readiness_retries_refusals_within_its_budget_and_says_why():
    """Arming waits for a position and a home; refusals (STATUSTEXT reasons kept) are retried every ``arm_retry_s``
    until ``arm_timeout_s`` after the first heartbeat, then the vehicle fails with the autopilot's words."""
    cfg = FlyConfig(command_timeout_s=0.5, arm_retry_s=1.0, arm_timeout_s=10.0)
    ctl = FlightController(Gateway(GatewayConfig(sysids=(1,), origin=ORIGIN)), cfg=cfg)
    _deliver(ctl, _from(_hb(m.MAV_AUTOPILOT_PX4), 1), 0.0)
    assert not _commands(ctl, 0.0) and ctl.vehicles[1].waiting_for == "a position (GPS fix), HOME_POSITION"
    _ready(ctl, 1, 1.0)
    sent = _commands(ctl, 1.0)
    assert [(x.command, x.param1, x.confirmation) for x in sent] == [(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0)]
    assert not _commands(ctl, 1.3)  # within the timeout
    resent = _commands(ctl, 1.6)
    assert resent and resent[0].confirmation == 1  # no ACK: sent again
    t = 1.7
    while t < 12.0:  # every try refused, with a reason
        _deliver(ctl, _from(m.MAVLink_statustext_message(m.MAV_SEVERITY_CRITICAL, b"PreArm: Need Position Estimate"), 1), t)
        ctl.handle(_from(m.MAVLink_command_ack_message(m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_RESULT_FAILED, 0, 0, 255, 190), 1), t)
        assert not _commands(ctl, t + 0.5)  # waits arm_retry_s
        t += 1.05
        _commands(ctl, t)
    v = ctl.vehicles[1]
    assert ctl.phase(1) == "failed" and v.arm_refusals >= 8 and ctl.counters["vehicles_failed"] == 1
    assert "not armed within 10 s" in v.failure and "PreArm: Need Position Estimate" in v.failure
    assert ctl.not_airborne() == {1: v.failure} and [e for e in ctl.events if e["event"] == "autopilot"]
    # PX4's long texts come in 50-character chunks with one id
    ctl2 = FlightController(Gateway(GatewayConfig(sysids=(1,), origin=ORIGIN)), cfg=cfg)
    _deliver(ctl2, _from(_hb(m.MAV_AUTOPILOT_PX4), 1), 0.0)
    txt = "Arming denied: Resolve system health failures first\t"
    for k in range(2):
        _deliver(ctl2, _from(m.MAVLink_statustext_message(m.MAV_SEVERITY_CRITICAL, txt[50 * k:50 * k + 50].encode(), 7, k), 1), 0.1)
    assert [t for _, t in ctl2.vehicles[1].texts] == ["Arming denied: Resolve system health failures first"]


def test_other_commands_are_retried_until_acked_then_given_up_and_ardupilot_takes_off_in_guided():
    ctl = FlightController(Gateway(GatewayConfig(sysids=(1,), origin=ORIGIN)), cfg=FlyConfig(command_retries=3, command_timeout_s=0.5))
    _deliver(ctl, _from(_hb(m.MAV_AUTOPILOT_PX4), 1), 0.0)
    _ready(ctl, 1, 0.0)
    assert _commands(ctl, 0.0)[0].command == m.MAV_CMD_COMPONENT_ARM_DISARM
    ctl.handle(_from(m.MAVLink_command_ack_message(m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_RESULT_ACCEPTED, 0, 0, 255, 190), 1), 0.1)
    for t in (0.1, 0.7, 1.3, 1.9):  # the takeoff, never acknowledged: 3 sends, then given up
        _commands(ctl, t)
    assert ctl.phase(1) == "failed" and "not accepted after 3 tries" in ctl.vehicles[1].failure
    # ArduPilot: GUIDED first, then arm, then takeoff with param7 = altitude above home
    ap = FlightController(Gateway(GatewayConfig(sysids=(2,), origin=ORIGIN)))
    _deliver(ap, _from(_hb(m.MAV_AUTOPILOT_ARDUPILOTMEGA), 2), 0.0)
    _ready(ap, 2, 0.0)
    first = _commands(ap, 0.0)
    assert [(x.command, x.param2) for x in first] == [(m.MAV_CMD_DO_SET_MODE, 4.0)]
    for cmd in (m.MAV_CMD_DO_SET_MODE, m.MAV_CMD_COMPONENT_ARM_DISARM):
        ap.handle(_from(m.MAVLink_command_ack_message(cmd, m.MAV_RESULT_ACCEPTED, 0, 0, 255, 190), 2), 0.1)
    tk = _commands(ap, 0.2)[0]
    assert (tk.command, tk.param7) == (m.MAV_CMD_NAV_TAKEOFF, 2.5)


def test_ardupilot_is_asked_for_its_gps_fix_and_arming_waits_for_its_home():
    ap = FlightController(Gateway(GatewayConfig(sysids=(1,), origin=ORIGIN)))
    hb = _from(_hb(m.MAV_AUTOPILOT_ARDUPILOTMEGA), 1)
    ap.gateway.handle(hb, 0.0)
    asked = ap.handle(hb, 0.0)
    assert [(x.command, int(x.param1)) for _, x in asked] == [(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION),
                                                               (m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GPS_RAW_INT)]
    _deliver(ap, _from(m.MAVLink_global_position_int_message(0, int(ORIGIN[0] * 1e7), int(ORIGIN[1] * 1e7), 0, 0, 0, 0, 0, 0), 1), 0.5)
    assert not _commands(ap, 0.6) and ap.vehicles[1].waiting_for == "HOME_POSITION"
    again = _commands(ap, 5.1)  # asked once more, 5 s later; still no arming
    assert [x.command for x in again] == [m.MAV_CMD_REQUEST_MESSAGE, m.MAV_CMD_SET_MESSAGE_INTERVAL]
    _ready(ap, 1, 6.0)
    assert _commands(ap, 6.1)[-1].command == m.MAV_CMD_DO_SET_MODE


def test_ardupilot_without_positions_by_the_second_request_is_asked_for_them():
    """A FlightController without a StreamRequester beside it (the API; the commands pair them) still gets positions
    from an ArduCopter that streams none unasked: no position by the second readiness request -> fly asks itself."""
    ap = FlightController(Gateway(GatewayConfig(sysids=(1,), origin=ORIGIN)))
    hb = _from(_hb(m.MAV_AUTOPILOT_ARDUPILOTMEGA), 1)
    ap.gateway.handle(hb, 0.0)
    assert all(int(x.param1) != m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT for _, x in ap.handle(hb, 0.0))
    again = _commands(ap, 5.1)
    assert [(x.command, int(x.param1), x.param2) for x in again][-1] == (m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5e4)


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


def _fly(sitl_kw, policy_factory, seconds, n, lms, scale=SCALE, horizon_s=120.0):
    """Fly ``n`` SITL vehicles in lock-step with the gateway and the controller (real MAVLink bytes, simulated time:
    ``bridge.evaluate.LockStepLoop``) until every one has been in the fly phase for ``seconds``, within a generous
    simulated ``horizon_s``; returns (controller, start positions, end positions)."""
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    fcfg = FlyConfig(world_scale_m=scale)
    pol = policy_factory(fcfg)
    ctl = FlightController(gw, pol, fcfg)
    mr = getattr(getattr(pol, "policy", None), "multirotor", None)
    sw = Swarm(SitlConfig(n_vehicles=n, landmarks_ned_m=lms, multirotor=mr, **sitl_kw))
    loop = LockStepLoop(sw, gw, [StreamRequester(sysids=gw.cfg.sysids), ctl])  # as the fly command runs it
    p0 = sw.pos.numpy().copy()
    assert loop.run_until(horizon_s, lambda: len(ctl.flying()) == n), {s: ctl.phase(s) for s in ctl.vehicles}
    t_fly = loop.t
    loop.run_until(min(horizon_s + seconds, t_fly + seconds), lambda: False)
    return ctl, p0, sw.pos.numpy().copy()


def test_ardupilot_scripted_policy_reaches_landmarks():
    lms = ((6.0, 2.0, -2.5), (-5.0, 4.0, -2.5), (0.0, -6.0, -2.5))
    ctl, p0, p1 = _fly({"autopilot": "ardupilot"}, ScriptedPolicy, 8.0, 3, lms)
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["fly"] * 3, ctl.counters
    lm = np.asarray(lms)
    d0 = np.linalg.norm(p0[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    d1 = np.linalg.norm(p1[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum()
    assert d1 < 0.3 * d0, (d0, d1)


def test_px4_flies_the_shipped_defended_policy_to_its_landmarks():
    """The shipped N=3 policy, by name, at its trained 10 m per unit, on the PX4 flavour with the policy's own velocity
    loop (SitlConfig.multirotor): the vehicles close most of the distance to their designated landmarks (agent i =
    sysid i + 1 to landmark i, the designated reward's) in 10 s (measured: 5.8 m -> 1.5 m mean)."""
    lms = ((6.0, 2.0, -2.5), (-5.0, 4.0, -2.5), (0.0, -6.0, -2.5))
    pol_box = {}

    def make(fcfg):
        pol_box["p"] = CheckpointPolicy("coop_nav_n3", fcfg)
        return pol_box["p"]

    ctl, p0, p1 = _fly({"autopilot": "px4"}, make, 10.0, 3, lms, scale=None)
    pol = pol_box["p"]
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["fly"] * 3, ctl.counters
    assert pol.steps > 50 and pol.last_setpoints is not None
    assert ctl.counters["setpoints_sent"] > 50
    lm = np.asarray(lms)
    d0 = np.linalg.norm(p0[:, :2] - lm[:, :2], axis=-1)
    d1 = np.linalg.norm(p1[:, :2] - lm[:, :2], axis=-1)
    assert d1.mean() < 0.35 * d0.mean() and d1.max() < 4.0, (d0, d1)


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
