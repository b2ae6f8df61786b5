"""SITL vehicle state machines, driven without sockets: swarm.handle(i, msg, now) / swarm.tick(now)."""

from __future__ import annotations

import io
import json
import math

import pytest
import torch

from sim import physics
from sim.attacks import AttackConfig, BiasAttack, ReplacementAttack
from sim.sitl.config import SitlConfig, config_from_dict
from sim.sitl.vehicle import IDLE, SETPOINT, Swarm, m, px4_custom_mode

NAN = float("nan")
GCS = (255, 190)


def _cmd(sw: Swarm, i: int, command: int, *params: float, now: float = 0.0, target: int | None = None):
    p = list(params) + [0.0] * (7 - len(params))
    msg = m.MAVLink_command_long_message(i + 1 if target is None else target, 1, command, 0, *p)
    msg._header = m.MAVLink_header(msg.id, srcSystem=GCS[0], srcComponent=GCS[1])
    return sw.handle(i, msg, now)


def _ack(replies) -> int:
    acks = [r for r in replies if r.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1, replies
    return acks[0].result


def _vel_sp(i: int, vn: float, ve: float, vd: float, mask: int = 3527, frame: int = m.MAV_FRAME_LOCAL_NED):
    return m.MAVLink_set_position_target_local_ned_message(0, i + 1, 1, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)


def _pos_sp(i: int, n: float, e: float, d: float):
    return m.MAVLink_set_position_target_local_ned_message(0, i + 1, 1, m.MAV_FRAME_LOCAL_NED, 3576, n, e, d, 0, 0, 0, 0, 0, 0, 0, 0)


def _run(sw: Swarm, t: float, seconds: float, feed=None, dt: float = 0.02) -> float:
    for _ in range(int(round(seconds / dt))):
        t += dt
        if feed is not None:
            for i, msg in feed:
                sw.handle(i, msg, t)
        sw.tick(t)
    return t


def _fly_px4(sw: Swarm, i: int = 0) -> float:
    assert _ack(_cmd(sw, i, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    assert _ack(_cmd(sw, i, m.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, NAN)) == m.MAV_RESULT_ACCEPTED
    return _run(sw, 0.0, 5.0)


def test_heartbeat_reflects_armed_state_and_modes():
    sw = Swarm(SitlConfig(n_vehicles=2))
    hb = sw.vehicles[0].heartbeat()
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    t = _fly_px4(sw)
    hb = sw.vehicles[0].heartbeat()
    assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == m.MAV_STATE_ACTIVE
    assert hb.custom_mode == px4_custom_mode(4, 3)  # AUTO.LOITER after takeoff
    assert float(sw.pos[0, 2]) == pytest.approx(-2.5, abs=0.1)  # MIS_TAKEOFF_ALT
    assert float(sw.pos[1, 2]) == 0.0  # the other vehicle did not move
    sw.handle(0, _vel_sp(0, 1, 0, 0, mask=2503), t)
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_SET_MODE, 1, 6, 0, now=t)) == m.MAV_RESULT_ACCEPTED
    assert sw.vehicles[0].heartbeat().custom_mode == 6 << 16

    ap = Swarm(SitlConfig(n_vehicles=1, autopilot="ardupilot"))
    assert ap.vehicles[0].heartbeat().autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert _ack(_cmd(ap, 0, m.MAV_CMD_DO_SET_MODE, 1, 4)) == m.MAV_RESULT_ACCEPTED
    assert ap.vehicles[0].heartbeat().custom_mode == 4  # GUIDED


def test_px4_offboard_velocity_moves_at_commanded_speed_and_failsafe_holds():
    sw = Swarm(SitlConfig(n_vehicles=3))
    t = _fly_px4(sw, 1)
    sp = _vel_sp(1, 2.0, -1.0, 0.0, mask=2503)
    # offboard without a setpoint stream is rejected (PX4 needs setpoints first)
    assert _ack(_cmd(sw, 1, m.MAV_CMD_DO_SET_MODE, 1, 6, 0, now=t)) == m.MAV_RESULT_TEMPORARILY_REJECTED
    sw.handle(1, sp, t)
    assert _ack(_cmd(sw, 1, m.MAV_CMD_DO_SET_MODE, 1, 6, 0, now=t)) == m.MAV_RESULT_ACCEPTED
    t = _run(sw, t, 1.0, feed=[(1, sp)])
    p0 = sw.pos[1].clone()
    t = _run(sw, t, 2.0, feed=[(1, sp)])
    d = sw.pos[1] - p0
    assert d[0].item() == pytest.approx(4.0, rel=0.02) and d[1].item() == pytest.approx(-2.0, rel=0.02)
    assert abs(d[2].item()) < 0.01
    assert sw.vel[1].tolist() == pytest.approx([2.0, -1.0, 0.0], abs=1e-6)
    assert sw.phase[1] == SETPOINT
    # stop sending: after COM_OF_LOSS_T (1 s) the vehicle falls back to Hold and stops
    t = _run(sw, t, 3.0)
    v = sw.vehicles[1]
    assert v.counters["offboard_failsafes"] == 1
    assert v.custom_mode == px4_custom_mode(4, 3)
    assert torch.linalg.vector_norm(sw.vel[1]).item() < 0.05


def test_ardupilot_guided_only_and_type_masks():
    sw = Swarm(SitlConfig(n_vehicles=2, autopilot="ardupilot"))
    sp = _vel_sp(0, 0.0, 1.5, 0.0, mask=3527)
    assert _ack(_cmd(sw, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    # takeoff outside GUIDED fails, as ArduCopter
    assert _ack(_cmd(sw, 0, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)) == m.MAV_RESULT_FAILED
    sw.handle(0, sp, 0.0)
    assert sw.vehicles[0].counters["rx_setpoint_ignored"] == 1
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_SET_MODE, 1, 4)) == m.MAV_RESULT_ACCEPTED
    assert _ack(_cmd(sw, 0, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4.0)) == m.MAV_RESULT_ACCEPTED
    t = _run(sw, 0.0, 6.0)
    assert float(sw.pos[0, 2]) == pytest.approx(-4.0, abs=0.1)  # param7 = metres above home
    p0 = sw.pos[0].clone()
    t = _run(sw, t, 2.0, feed=[(0, sp)])
    d = (sw.pos[0] - p0).tolist()
    assert d[1] == pytest.approx(1.5 * 2.0, rel=0.1) and abs(d[0]) < 0.01
    # 2503 also works (yaw applied)
    sw.handle(0, _vel_sp(0, 1.0, 0.0, 0.0, mask=2503), t)
    t = _run(sw, t, 1.0, feed=[(0, _vel_sp(0, 1.0, 0.0, 0.0, mask=2503))])
    assert sw.vel[0].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    # position setpoint in the vehicle's local frame (origin = its spawn point)
    target = (3.0, -2.0, -5.0)
    t = _run(sw, t, 12.0, feed=[(0, _pos_sp(0, *target))])
    local = (sw.pos[0] - sw.spawn[0]).tolist()
    assert local == pytest.approx(list(target), abs=0.05)
    # GUID_TIMEOUT (3 s) applies to velocity targets only: a position target is kept (no failsafe), in GUIDED
    t = _run(sw, t, 4.0)
    assert sw.vehicles[0].custom_mode == 4 and sw.vehicles[0].counters["offboard_failsafes"] == 0
    assert (sw.pos[0] - sw.spawn[0]).tolist() == pytest.approx(list(target), abs=0.05)
    # a velocity stream that stops: after 3 s the copter stops, still GUIDED
    t = _run(sw, t, 1.0, feed=[(0, sp)])
    t = _run(sw, t, 4.0)
    assert sw.vehicles[0].custom_mode == 4 and sw.vehicles[0].counters["offboard_failsafes"] == 1
    assert torch.linalg.vector_norm(sw.vel[0]).item() < 0.05


def test_land_disarms_and_disarm_in_air_denied():
    sw = Swarm(SitlConfig(n_vehicles=1))
    t = _fly_px4(sw)
    assert _ack(_cmd(sw, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, now=t)) == m.MAV_RESULT_DENIED
    assert _ack(_cmd(sw, 0, m.MAV_CMD_NAV_LAND, now=t)) == m.MAV_RESULT_ACCEPTED
    states, texts, touchdown, disarmed = [], [], None, None
    for _ in range(500):
        t += 0.02
        for _, msg in sw.tick(t):
            if msg.get_type() == "EXTENDED_SYS_STATE":
                states.append(msg.landed_state)
            elif msg.get_type() == "STATUSTEXT":
                texts.append(msg.text.rstrip("\t"))
        if touchdown is None and float(sw.pos[0, 2]) == 0.0:
            touchdown = t
        if disarmed is None and not sw.vehicles[0].armed:
            disarmed = t
    assert m.MAV_LANDED_STATE_LANDING in states
    assert float(sw.pos[0, 2]) == 0.0 and not sw.vehicles[0].armed and sw.phase[0] == IDLE
    assert states[-1] == m.MAV_LANDED_STATE_ON_GROUND
    # PX4: land detected ~1 s after touchdown, disarmed COM_DISARM_LAND (2 s) later; the mode stays AUTO.LAND
    assert 2.9 <= disarmed - touchdown <= 3.1
    assert sw.vehicles[0].custom_mode == px4_custom_mode(4, 6)
    assert "Landing detected" in texts and "Disarmed by landing" in texts


def test_bad_input_is_dropped_and_counted():
    sw = Swarm(SitlConfig(n_vehicles=2))
    t = _fly_px4(sw)
    pos_before = sw.pos.clone()
    # NaN in a used field
    bad = _vel_sp(0, NAN, 0.0, 0.0, mask=2503)
    assert sw.handle(0, bad, t) == []
    # wrong target sysid on a command and on a setpoint
    assert _cmd(sw, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, now=t, target=7) == []
    sw.handle(0, _vel_sp(4, 1.0, 0, 0), t)
    # acceleration-only / force setpoints are not supported
    sw.handle(0, m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0b110000111111, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0), t)
    # unknown frame
    sw.handle(0, _vel_sp(0, 1.0, 0, 0, frame=m.MAV_FRAME_MISSION), t)
    # NaN in a command
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_SET_MODE, NAN, 6, 0, now=t)) == m.MAV_RESULT_DENIED
    c = sw.vehicles[0].counters
    assert c["rx_nan"] == 2 and c["rx_unknown_target"] == 2 and c["rx_bad_setpoint"] == 2
    # an unsupported command gets an UNSUPPORTED ack, nothing else
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_FLIGHTTERMINATION, 1, now=t)) == m.MAV_RESULT_UNSUPPORTED
    _run(sw, t, 0.5)
    assert torch.allclose(sw.pos, pos_before, atol=0.05)  # nothing moved (but the hold settling)
    assert torch.isfinite(sw.pos).all()


def test_requests_intervals_params():
    sw = Swarm(SitlConfig(n_vehicles=1, telemetry_rate_hz=10.0))
    r = _cmd(sw, 0, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert _ack(r) == m.MAV_RESULT_ACCEPTED
    av = [x for x in r if x.get_type() == "AUTOPILOT_VERSION"][0]
    assert av.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    r = _cmd(sw, 0, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION)
    hp = [x for x in r if x.get_type() == "HOME_POSITION"][0]
    assert hp.latitude == pytest.approx(sw.cfg.home_lat_deg * 1e7, abs=20)

    def count(mtype: str, seconds: float, t0: float) -> tuple[int, float]:
        n, t = 0, t0
        for _ in range(int(seconds / 0.02)):
            t += 0.02
            n += sum(1 for _, x in sw.tick(t) if x.get_type() == mtype)
        return n, t

    n, t = count("GLOBAL_POSITION_INT", 2.0, 0.0)
    assert 19 <= n <= 21  # 10 Hz default
    assert _ack(_cmd(sw, 0, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 40000, now=t)) == m.MAV_RESULT_ACCEPTED
    n, t = count("GLOBAL_POSITION_INT", 2.0, t)
    assert 48 <= n <= 51  # 25 Hz
    _cmd(sw, 0, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1, now=t)
    n, t = count("GLOBAL_POSITION_INT", 1.0, t)
    assert n == 0
    hb, t = count("HEARTBEAT", 3.0, t)
    assert 2 <= hb <= 4  # 1 Hz
    # MAVSDK's set_takeoff_altitude on PX4 is a PARAM_SET of MIS_TAKEOFF_ALT
    pv = sw.handle(0, m.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.0, m.MAV_PARAM_TYPE_REAL32), t)
    assert pv[0].param_value == 7.0
    _cmd(sw, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1, now=t)
    _cmd(sw, 0, m.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, NAN, now=t)
    _run(sw, t, 8.0)
    assert float(sw.pos[0, 2]) == pytest.approx(-7.0, abs=0.1)
    assert len(sw.handle(0, m.MAVLink_param_request_list_message(1, 1), t)) == len(sw.vehicles[0].params)


def test_physics_is_sim_physics_batched():
    """One tick = sim.physics.integrate on all vehicles at once (with the rescaled mpe2 damping)."""
    cfg = SitlConfig(n_vehicles=4, spawn_spacing_m=10.0)
    sw = Swarm(cfg)
    sw.armed[:] = True
    sw.pos[:, 2] = -5.0
    sw.gain.zero_()
    sw.vel_ff[:] = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0], [3.0, 4.0, 0]], dtype=sw.dtype)
    pos0, vel0 = sw.pos.clone(), sw.vel.clone()
    sw.step_physics()
    damping = 1 - 0.75 ** (cfg.physics_dt_s / 0.1)
    dv = (sw.vel_ff - vel0) / cfg.physics_dt_s  # velocity change limited to max_accel, drag compensated on top
    acc = dv * torch.clamp(cfg.max_accel_m_s2 / torch.linalg.vector_norm(dv, dim=-1, keepdim=True), max=1.0) + vel0 * damping / cfg.physics_dt_s
    ref_pos, ref_vel = physics.integrate(pos0, vel0, acc, damping=damping, dt=cfg.physics_dt_s, max_speed=cfg.max_speed_m_s)
    assert torch.allclose(sw.pos, ref_pos) and torch.allclose(sw.vel, ref_vel)


def test_contact_forces_push_colliding_vehicles_apart():
    sw = Swarm(SitlConfig(n_vehicles=2, spawn_ned_m=((0, 0, -5), (0, 0.4, -5)), vehicle_radius_m=0.3))
    sw.armed[:] = True
    sw.gain.zero_()  # velocity control at 0: only contact moves them
    for _ in range(10):
        sw.step_physics()
    gap = (sw.pos[1, 1] - sw.pos[0, 1]).item()
    assert gap > 0.55  # pushed apart towards 2 * radius


def _report_table(out, n: int):
    """{reporter sysid: {entity id: (n, e, d)}} for vehicle-kind SWARM_PEER_REPORTs."""
    tab: dict[int, dict[int, tuple[float, float, float]]] = {}
    lm: dict[int, dict[int, tuple[float, float, float]]] = {}
    for i, msg in out:
        if msg.get_type() != "SWARM_PEER_REPORT":
            continue
        dest = tab if msg.entity_kind == m.SWARM_ENTITY_VEHICLE else lm
        for k in range(msg.count):
            dest.setdefault(i + 1, {})[msg.ids[k]] = (msg.north_m[k], msg.east_m[k], msg.down_m[k])
    return tab, lm


def test_peer_reports_honest_truth_and_byzantine_lies_in_truth_log_only():
    n = 5
    lms = ((10.0, 0.0, -2.0), (0.0, 10.0, -2.0), (-5.0, -5.0, 0.0))
    log = io.StringIO()
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=(2, 4), attack=AttackConfig(BiasAttack(mu=1.0, sigma=0.2), malicious=(1, 3)), peer_report_rate_hz=10.0)
    sw = Swarm(cfg, truth_log=log)
    out = sw.tick(0.0)
    veh, lm = _report_table(out, n)
    pos = sw.pos
    for j in range(1, n + 1):
        assert set(veh[j]) == set(range(1, n + 1)) and set(lm[j]) == {0, 1, 2}
        for e in range(1, n + 1):
            true = (pos[e - 1] - pos[j - 1]).tolist()
            lie = max(abs(a - b) for a, b in zip(veh[j][e], true))
            if j in (2, 4):
                assert lie > 0.5  # mu = 1 scenario unit = 10 m, sigma 2 m
            else:
                assert lie < 1e-4  # honest reports are exact (no noise configured)
        for k in range(3):
            true = (torch.tensor(lms[k], dtype=torch.float64) - pos[j - 1]).tolist()
            err = max(abs(a - b) for a, b in zip(lm[j][k], true))
            assert (err > 0.5) if j in (2, 4) else (err < 1e-4)
    recs = [json.loads(line) for line in log.getvalue().splitlines()]
    assert recs[0]["kind"] == "header" and recs[0]["malicious_sysids"] == [2, 4]
    assert recs[0]["attack"]["model"]["model"] == "bias"
    state = recs[1]
    assert state["kind"] == "state" and [r["sysid"] for r in state["lies"]] == [2, 4]
    sent = state["lies"][0]["sent_rel_ned_m"]
    assert sent[0] == pytest.approx(list(veh[2][1]), abs=1e-4)  # the log has exactly what went on the wire
    # nothing on the wire says who lies: every report has the same fields
    fields = {tuple(msg.get_fieldnames()) for _, msg in out if msg.get_type() == "SWARM_PEER_REPORT"}
    assert len(fields) == 1


def test_peer_reports_replacement_noise_range_and_chunking():
    n = 20
    cfg = SitlConfig(n_vehicles=n, spawn_spacing_m=2.0, peer_noise_std_m=0.5, byzantine=(1,), attack=ReplacementAttack(low=-1.0, high=1.0), seed=3)
    sw = Swarm(cfg)
    out = sw.tick(0.0)
    reps = [(i, x) for i, x in out if x.get_type() == "SWARM_PEER_REPORT" and i == 5]
    assert [x.chunk for _, x in reps] == [0, 1] and all(x.n_chunks == 2 for _, x in reps)
    assert sum(x.count for _, x in reps) == n  # 20 vehicles in 16 + 4
    veh, _ = _report_table(out, n)
    errs = torch.tensor([[veh[6][e][k] - (sw.pos[e - 1, k] - sw.pos[5, k]).item() for k in range(3)] for e in range(1, n + 1) if e != 6])
    assert 0.3 < errs.std().item() < 0.7  # noise std 0.5 m
    # replacement: the liar's reported positions are within the U(-1, 1) box (scenario units x 10 m)
    liar_abs = torch.tensor([veh[1][e] for e in range(1, n + 1)], dtype=torch.float64) + sw.pos[0]
    assert liar_abs[:, :2].abs().max().item() <= 10.0 + 1e-6
    # sensing range: nobody further than 3 m is reported
    sw2 = Swarm(SitlConfig(n_vehicles=9, spawn_spacing_m=2.5, sensing_range_m=3.0))
    veh2, _ = _report_table(sw2.tick(0.0), 9)
    assert set(veh2[5]) == {2, 4, 5, 6, 8}  # the centre vehicle sees its 4 grid neighbours + itself


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="n_vehicles"):
        SitlConfig(n_vehicles=0)
    with pytest.raises(ValueError, match="byzantine"):
        SitlConfig(n_vehicles=3, byzantine=(4,))
    with pytest.raises(ValueError, match="autopilot"):
        SitlConfig(autopilot="inav")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="speedup"):
        SitlConfig(speedup=math.nan)
    with pytest.raises(ValueError, match="sitl.telemetry_hz"):
        config_from_dict({"telemetry_hz": 5})
    cfg = config_from_dict({"n_vehicles": 4, "byzantine": [3], "attack": {"model": "bias", "mu": 1.0, "sigma": 0.0, "malicious": [2]}})
    assert cfg.byzantine == (3,) and isinstance(cfg.attack, AttackConfig)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.sampled_from([0.0, 1.0, 4.0, 6.0, 21196.0, -1.0]))
_commands = st.sampled_from([400, 22, 21, 20, 176, 512, 511, 520, 410, 178, 185, 246, 0, 65535])


@settings(max_examples=60, deadline=None)
@given(
    ops=st.lists(
        st.one_of(
            st.tuples(st.just("cmd"), _commands, st.lists(_floats, min_size=7, max_size=7), st.integers(0, 3)),
            st.tuples(st.just("sp"), st.integers(0, 4095), st.lists(_floats, min_size=7, max_size=7), st.sampled_from([1, 7, 8, 9, 12, 0])),
        ),
        max_size=25,
    ),
    autopilot=st.sampled_from(["px4", "ardupilot"]),
)
def test_random_commands_and_setpoints_never_crash_or_corrupt_state(ops, autopilot):
    sw = Swarm(SitlConfig(n_vehicles=2, autopilot=autopilot))
    t = 0.0
    for op in ops:
        t += 0.1
        if op[0] == "cmd":
            _, command, params, target = op
            replies = _cmd(sw, 0, command, *params, now=t, target=target)
            assert len([r for r in replies if r.get_type() != "STATUSTEXT"]) <= 2  # ACK (+ a requested message); denials add a STATUSTEXT
            if target in (0, 1):
                assert [r.get_type() for r in replies][0] == "COMMAND_ACK"
        else:
            _, mask, vals, frame = op
            msg = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *vals[:3], *vals[3:6], 0, 0, 0, vals[6], 0)
            assert sw.handle(0, msg, t) == []
        out = sw.tick(t)
        assert all(isinstance(i, int) and 0 <= i < 2 for i, _ in out)
    assert torch.isfinite(sw.pos).all() and torch.isfinite(sw.vel).all()
    assert float(sw.pos[:, 2].max()) <= 0.0  # never below ground
    assert torch.linalg.vector_norm(sw.vel, dim=-1).max().item() <= sw.cfg.max_speed_m_s + 1e-6 + 9.81 * sw.cfg.physics_dt_s
    enc = m.MAVLink(None, 1, 1)
    for _, msg in sw.tick(t + 1.0):
        msg.pack(enc)  # whatever happened, the telemetry still encodes


def test_px4_arm_in_offboard_follows_the_setpoint_and_climbs():
    sw = Swarm(SitlConfig(n_vehicles=1))
    up = _vel_sp(0, 0.0, 0.0, -1.0, mask=3527)
    sw.handle(0, up, 0.0)
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_SET_MODE, 1, 6, 0)) == m.MAV_RESULT_ACCEPTED
    assert _ack(_cmd(sw, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    assert sw.phase[0] == SETPOINT
    _run(sw, 0.0, 2.0, feed=[(0, up)])
    assert float(sw.pos[0, 2]) == pytest.approx(-2.0 + 0.125 / 2, abs=0.1)  # 1 m/s up after a 0.125 s ramp


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"))])
def test_device_is_honoured(device):
    sw = Swarm(SitlConfig(n_vehicles=3, peer_noise_std_m=0.1, byzantine=(2,), landmarks_ned_m=((5.0, 0.0, -1.0),)), device=device)
    assert sw.pos.device.type == device and sw.intervals.device.type == device
    t = _fly_px4(sw, 0)
    out = sw.tick(t + 0.1)
    assert any(x.get_type() == "SWARM_PEER_REPORT" for _, x in out)
    assert float(sw.pos[0, 2]) == pytest.approx(-2.5, abs=0.1)


def _px4_offboard_velocity(sw: Swarm, vn: float, seconds: float, i: int = 0) -> tuple[float, float]:
    """Fly vehicle i in PX4 offboard at vn m/s north for ``seconds``; returns (speed at the end, mean speed over the last second)."""
    t = _fly_px4(sw, i)
    sp = _vel_sp(i, vn, 0.0, 0.0, mask=3527)
    sw.handle(i, sp, t)
    assert _ack(_cmd(sw, i, m.MAV_CMD_DO_SET_MODE, 1, 6, 0, now=t)) == m.MAV_RESULT_ACCEPTED
    t = _run(sw, t, seconds - 1.0, feed=[(i, sp)])
    p0 = float(sw.pos[i, 0])
    _run(sw, t, 1.0, feed=[(i, sp)])
    return float(sw.vel[i, 0]), float(sw.pos[i, 0]) - p0


@pytest.mark.parametrize("speed", [5.0, 10.0])
def test_commanded_speed_is_flown_above_the_old_drag_cap(speed):
    """Review #1: the acceleration limit used to include the damping drag, so nothing flew faster than 2.86 m/s."""
    sw = Swarm(SitlConfig(n_vehicles=1))
    v_end, mean = _px4_offboard_velocity(sw, speed, 4.0)
    assert v_end == pytest.approx(speed, abs=1e-3)
    assert mean == pytest.approx(speed, rel=0.01)
    assert abs(float(sw.vel[0, 1])) < 1e-6 and abs(float(sw.vel[0, 2])) < 1e-3


def test_speed_is_capped_at_max_speed_and_position_targets_fly_fast():
    cfg = SitlConfig(n_vehicles=1, max_speed_m_s=12.0)
    v_end, mean = _px4_offboard_velocity(Swarm(cfg), 30.0, 5.0)
    assert v_end == pytest.approx(12.0, abs=1e-3) and mean == pytest.approx(12.0, rel=0.01)
    # a far position target (gain 1/s) is approached at the speed cap too, not at 2.86 m/s
    ap = Swarm(SitlConfig(n_vehicles=1, autopilot="ardupilot", max_speed_m_s=8.0))
    _cmd(ap, 0, m.MAV_CMD_DO_SET_MODE, 1, 4)
    _cmd(ap, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(ap, 0, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)
    t = _run(ap, 0.0, 4.0)
    ap.handle(0, _pos_sp(0, 100.0, 0.0, -3.0), t)
    _run(ap, t, 3.0)
    assert float(ap.vel[0, 0]) == pytest.approx(8.0, abs=1e-3)


def _ap_guided_airborne(cfg: SitlConfig | None = None) -> tuple[Swarm, float]:
    sw = Swarm(cfg or SitlConfig(n_vehicles=1, autopilot="ardupilot"))
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_SET_MODE, 1, 4)) == m.MAV_RESULT_ACCEPTED
    assert _ack(_cmd(sw, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)) == m.MAV_RESULT_ACCEPTED
    assert _ack(_cmd(sw, 0, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)) == m.MAV_RESULT_ACCEPTED
    return sw, _run(sw, 0.0, 6.0)


def test_ardupilot_single_position_target_is_kept_past_guid_timeout():
    """Review #2: one GUIDED position target ('fly to here') is flown to, not dropped after GUID_TIMEOUT."""
    sw, t = _ap_guided_airborne()
    sw.handle(0, _pos_sp(0, 30.0, 0.0, -5.0), t)  # sent once
    t = _run(sw, t, 20.0)
    assert (sw.pos[0] - sw.spawn[0]).tolist() == pytest.approx([30.0, 0.0, -5.0], abs=0.1)
    assert sw.vehicles[0].counters["offboard_failsafes"] == 0 and sw.vehicles[0].custom_mode == 4
    # position + velocity (type_mask 0xDC0 = 3520): the timeout zeroes the velocity part, the position target stays
    pv = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 3520, 10.0, 5.0, -5.0, 1.0, 0.0, 0.0, 0, 0, 0, 0, 0)
    sw.handle(0, pv, t)
    t = _run(sw, t, 25.0)
    assert sw.vehicles[0].counters["offboard_failsafes"] == 1
    assert (sw.pos[0] - sw.spawn[0]).tolist() == pytest.approx([10.0, 5.0, -5.0], abs=0.1)
    # PX4 flavour is unchanged: offboard needs the stream whatever it holds (COM_OF_LOSS_T -> Hold)
    px = Swarm(SitlConfig(n_vehicles=1))
    t = _fly_px4(px)
    px.handle(0, _pos_sp(0, 30.0, 0.0, -5.0), t)
    assert _ack(_cmd(px, 0, m.MAV_CMD_DO_SET_MODE, 1, 6, 0, now=t)) == m.MAV_RESULT_ACCEPTED
    t = _run(px, t, 3.0)
    assert px.vehicles[0].counters["offboard_failsafes"] == 1 and px.vehicles[0].custom_mode == px4_custom_mode(4, 3)


def test_do_change_speed_sets_the_vehicle_speed_limit():
    """Review #3: DO_CHANGE_SPEED used to be ACCEPTED and ignored."""
    sw = Swarm(SitlConfig(n_vehicles=2))
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1)) == m.MAV_RESULT_ACCEPTED
    assert sw.vehicles[0].speed_limit() == (3.0, 12.0, 12.0) and sw.vehicles[1].speed_limit() == (12.0, 12.0, 12.0)
    v_end, mean = _px4_offboard_velocity(sw, 8.0, 4.0)
    assert v_end == pytest.approx(3.0, abs=1e-3) and mean == pytest.approx(3.0, rel=0.01)  # 8 m/s commanded, 3 flown
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, 1, -1)) == m.MAV_RESULT_ACCEPTED  # -1: no change
    assert sw.vehicles[0].speed_limit()[0] == 3.0
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, 2, 0.5)) == m.MAV_RESULT_ACCEPTED  # climb speed
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, 1, 50.0)) == m.MAV_RESULT_ACCEPTED  # capped at max_speed_m_s
    assert sw.vehicles[0].speed_limit() == (12.0, 0.5, 12.0)
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, 2, -2)) == m.MAV_RESULT_ACCEPTED  # -2: default
    assert sw.vehicles[0].speed_limit() == (12.0, 12.0, 12.0)
    for bad in ((1, 0.0), (1, -5.0), (7, 2.0)):
        assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, *bad)) == m.MAV_RESULT_DENIED
    assert _ack(_cmd(sw, 0, m.MAV_CMD_DO_CHANGE_SPEED, 1, NAN)) == m.MAV_RESULT_DENIED
    assert sw.vehicles[0].counters["rx_nan"] == 1
    # climb limit applies to takeoff
    up = Swarm(SitlConfig(n_vehicles=1))
    _cmd(up, 0, m.MAV_CMD_DO_CHANGE_SPEED, 2, 0.5)
    _cmd(up, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(up, 0, m.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, NAN)
    _run(up, 0.0, 1.0)
    assert -float(up.vel[0, 2]) == pytest.approx(0.5, abs=1e-3)


def _global_sp(lat_int: int, lon_int: int, alt: float, mask: int = 3576, vel=(0.0, 0.0, 0.0), frame: int = m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    return m.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, mask, lat_int, lon_int, alt, *vel, 0, 0, 0, 0, 0)


def test_absurd_setpoints_are_dropped_and_counted_valid_velocity_only_global_kept():
    """Review #4: lat_int 2^31-1, alt 1e30 and local 3e38 were accepted; a velocity-only GLOBAL_INT with NaN alt was dropped."""
    sw, t = _ap_guided_airborne(SitlConfig(n_vehicles=1, autopilot="ardupilot", max_distance_m=1000.0))
    c = sw.vehicles[0].counters
    hold = sw.target[0].clone()
    lat0, lon0 = int(round(sw.cfg.home_lat_deg * 1e7)), int(round(sw.cfg.home_lon_deg * 1e7))
    bad = [
        _global_sp(2**31 - 1, lon0, 5.0),                          # latitude 214 deg
        _global_sp(lat0, -(2**31), 5.0),                            # longitude -214 deg
        _global_sp(lat0, lon0, 1e30),                               # 1e30 m up
        _global_sp(lat0 + 1_000_000, lon0, 5.0),                    # 0.1 deg = 11 km away > max_distance_m
        m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 3576, 3e38, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0),
        m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_OFFSET_NED, 3576, 0, 1500.0, 0, 0, 0, 0, 0, 0, 0, 0, 0),
    ]
    for msg in bad:
        assert sw.handle(0, msg, t) == []
    assert c["rx_bad_setpoint"] == len(bad) and c["rx_nan"] == 0
    assert torch.equal(sw.target[0], hold)
    t = _run(sw, t, 1.0)
    assert torch.isfinite(sw.pos).all() and torch.linalg.vector_norm(sw.vel[0]).item() < 0.05
    # velocity-only GLOBAL_INT (ArduPilot's 3527): position fields unused, so a NaN alt / zero lat-lon are fine
    vel_only = _global_sp(0, 0, NAN, mask=3527, vel=(0.0, 2.0, 0.0))
    t = _run(sw, t, 2.0, feed=[(0, vel_only)])
    assert c["rx_nan"] == 0 and c["rx_bad_setpoint"] == len(bad)
    assert sw.vel[0].tolist() == pytest.approx([0.0, 2.0, 0.0], abs=1e-3)
    # a sane global position target 20 m north is accepted and reached
    north20 = lat0 + int(round(math.degrees(20.0 / 6378137.0) * 1e7))
    t = _run(sw, t, 12.0, feed=[(0, _global_sp(north20, lon0, 5.0))])
    assert float(sw.pos[0, 0]) == pytest.approx(20.0, abs=0.1) and float(sw.pos[0, 2]) == pytest.approx(-5.0, abs=0.1)


def test_body_ned_position_is_rotated_and_relative_to_the_current_position():
    """Review #6: MAV_FRAME_BODY_NED positions were added to the spawn point; ArduCopter adds the current position."""
    sw, t = _ap_guided_airborne()
    face_east = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, math.pi / 2, 0)
    t = _run(sw, t, 3.0, feed=[(0, face_east)])  # fly 3 m north, facing east
    start = sw.pos[0].clone()
    body = m.MAVLink_set_position_target_local_ned_message(0, 1, 1, m.MAV_FRAME_BODY_NED, 3576, 4.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    sw.handle(0, body, t)
    t = _run(sw, t, 12.0)
    d = (sw.pos[0] - start).tolist()
    assert d == pytest.approx([0.0, 4.0, 0.0], abs=0.1)  # 4 m forward = east, from where it was


def test_time_boot_ms_is_the_simulated_time_of_the_state():
    """Review #7: time_boot_ms was the (jittery, wall-derived) tick time, not the time physics had reached."""
    log = io.StringIO()
    sw = Swarm(SitlConfig(n_vehicles=2, landmarks_ned_m=((5.0, 0.0, -1.0),)), truth_log=log)
    stamps: dict[str, list[tuple[int, int]]] = {}
    t = 0.0
    for k in range(150):
        t = k * 0.02 + (0.009 if k % 3 else 0.004)  # ticks arrive late by a few ms, as on a loaded machine
        for _, msg in sw.tick(t):
            if hasattr(msg, "time_boot_ms"):
                stamps.setdefault(msg.get_type(), []).append((msg.time_boot_ms, sw.steps))
    assert {"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "SWARM_PEER_REPORT"} <= set(stamps)
    for mtype, st in stamps.items():
        assert all(tb == steps * 20 for tb, steps in st), (mtype, st[:5])  # 20 ms physics steps, exactly
    recs = [json.loads(x) for x in log.getvalue().splitlines()[1:]]
    reports = sorted({tb for tb, _ in stamps["SWARM_PEER_REPORT"]})
    assert [round(r["t"] * 1000) for r in recs] == reports  # truth log and wire share the clock
