"""The socket-free gateway, driven with real MAVLink bytes from the SITL's own state machines
(``sim.sitl.Swarm``: encoded per vehicle, decoded by :class:`bridge.links.Decoder`)."""

import math

import numpy as np
import pytest
import torch

from agents.consensus import make_defense
from bridge.gateway import Gateway, GatewayConfig, gateway_config_from_dict
from bridge.links import Decoder, dialect
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import SitlConfig, Swarm

m = dialect()


def _wire(cfg: SitlConfig, cycles: int, drop=lambda t, i, msg: False):
    """Run the SITL swarm socket-free for ``cycles`` report cycles; yield (t, decoded msg) as the gateway would get them."""
    sw = Swarm(cfg)
    encs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(cfg.n_vehicles)]
    dec = Decoder()
    out, truth = [], []
    dt = 1.0 / cfg.peer_report_rate_hz / 2
    for k in range(2 * cycles):
        t = k * dt
        for i, msg in sw.tick(t):
            if drop(t, i, msg):
                continue
            data = bytes(msg.pack(encs[i]))
            encs[i].seq = (encs[i].seq + 1) % 256
            out.extend((t, d) for d in dec.feed(data, datagram=True))
        truth.append((int(t * 1000), torch.cat([sw.pos, sw.landmarks]).numpy().copy()))
    return out, dict(truth), sw


def _origin(cfg):
    return (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)


def _run(gw, msgs):
    cycles = []
    for t, msg in msgs:
        cycles.extend(gw.handle(msg, t))
    return cycles


def test_many_vehicles_chunked_reports_fuse_to_truth():
    n = 20  # > 16 entities per kind: every vehicle report comes in 2 chunks
    lms = tuple((float(3 * k), float(-2 * k), -2.0) for k in range(3))
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=(3, 7, 11), attack=AttackConfig(BiasAttack(5.0, 2.0), malicious=(2, 6, 10)))
    msgs, truth, _ = _wire(cfg, 8)
    gw = Gateway(GatewayConfig(origin=_origin(cfg), sysids=tuple(range(1, n + 1))))
    cycles = _run(gw, msgs)
    assert len(cycles) >= 6 and gw.counters["report_chunks"] > gw.counters["reports_complete"]
    last = cycles[-1]
    assert len(last.entities) == n + 3 and last.sysids == tuple(range(1, n + 1))
    tr = truth[last.time_boot_ms]
    honest = [i for i, s in enumerate(last.sysids) if s not in (3, 7, 11)]
    err = np.linalg.norm(last.fused[honest] - tr[None], axis=-1)
    assert err.max() < 0.05, err.max()
    assert np.linalg.norm(last.baseline[honest] - tr[None], axis=-1).mean() > 5.0
    assert tuple(s for s, f in zip(last.sysids, last.suspects) if f) == (3, 7, 11)


@pytest.mark.parametrize("kernels", [True, False])
@pytest.mark.parametrize("name", ["geomed", "geomed_su"])
def test_geomedian_shortcut_equals_the_defense_itself(name, kernels):
    g = torch.Generator().manual_seed(0)
    R, E = 6, 9
    rep = torch.randn(R, E, 3, generator=g, dtype=torch.float64)
    rep[1] += 400.0
    rep[4, :3] = math.nan  # entities not reported by one reporter
    rep[:, 8] = math.nan  # an entity nobody reported
    gw = Gateway(GatewayConfig(defense=name, defense_params={"beta": 1.0} if name == "geomed_su" else {}, baseline=None,
                               kernels=kernels))  # the compiled cycle (default) and the torch cycle
    valid = torch.isfinite(rep).all(-1)
    fused = gw._fuse_claims(rep.numpy(), valid.numpy(), np.full((E, 3), np.nan))[1]
    from agents.consensus import geometric_median

    ref = torch.full((E, 3), math.nan, dtype=torch.float64)
    ref[:8] = geometric_median(torch.where(valid[..., None], rep, 0.0).transpose(0, 1)[:8], mask=valid.T[:8])
    own = torch.where(valid[..., None], rep, ref[None])
    direct = make_defense(name, **({"beta": 1.0} if name == "geomed_su" else {}))(own[None], rep[None], valid.any(-1)[None])[0]
    np.testing.assert_allclose(fused[:, :8], direct[:, :8].numpy(), rtol=0, atol=1e-9)
    assert np.isnan(fused[:, 8]).all()


@pytest.mark.parametrize("defense", ["mean", "krum", "geomed_su_excl", "coord_median", "wmsr"])
def test_any_defense_plugs_in(defense):
    cfg = SitlConfig(n_vehicles=5, landmarks_ned_m=((5.0, 5.0, -1.0),), byzantine=(1,), attack=AttackConfig(BiasAttack(50.0, 10.0), malicious=(0,)))
    msgs, truth, _ = _wire(cfg, 6)
    gw = Gateway(GatewayConfig(defense=defense, origin=_origin(cfg), sysids=tuple(range(1, 6))))
    last = _run(gw, msgs)[-1]
    err = np.linalg.norm(last.fused[1:] - truth[last.time_boot_ms][None], axis=-1).mean()
    if defense == "mean":
        assert err > 50.0
    else:
        assert err < 5.0, (defense, err)


def test_silent_reporter_leaves_the_rows_and_missing_positions_are_counted():
    cfg = SitlConfig(n_vehicles=4, landmarks_ned_m=((5.0, 0.0, -1.0),))
    # vehicle 3 stops reporting at t = 1 s; vehicle 4 never sends its position
    msgs, _, _ = _wire(cfg, 40, drop=lambda t, i, msg: (i == 2 and t > 1.0 and msg.get_msgId() == m.MAVLINK_MSG_ID_SWARM_PEER_REPORT)
                       or (i == 3 and msg.get_msgId() in (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED)))
    gw = Gateway(GatewayConfig(origin=_origin(cfg), max_report_age_s=0.5, sysids=(1, 2, 3, 4)))
    cycles = _run(gw, [(t, x) for t, x in msgs if t <= 3.1])
    timeouts = gw.counters["cycles_by_timeout"]
    assert timeouts > 0  # missing expected reporters: cycles fused at their deadline
    cycles += _run(gw, [(t, x) for t, x in msgs if t > 3.1])
    assert gw.counters["reports_no_own_position"] > 0
    # while vehicle 3 is still expected (active_age_s after its last report) it is a receiver without a report
    mid = [cy for cy in cycles if 1.1 < cy.t < 2.9]
    assert mid and all(3 in cy.sysids and not cy.mask[cy.sysids.index(3)] for cy in mid)
    assert all(np.isnan(cy.reports[cy.sysids.index(3)]).all() for cy in mid)
    # then it no longer holds cycles back and leaves the rows; vehicle 4 (no position) never reported
    last = cycles[-1]
    assert last.t > 3.1 and last.sysids == (1, 2) and last.mask.all()
    assert all(4 not in cy.sysids or not cy.mask[cy.sysids.index(4)] for cy in cycles)
    assert gw.counters["cycles_by_timeout"] == timeouts  # once not expected, nobody holds a cycle back


def test_bad_reports_are_counted():
    cfg = SitlConfig(n_vehicles=2, landmarks_ned_m=((1.0, 0.0, 0.0),))
    msgs, _, _ = _wire(cfg, 3)
    gw = Gateway(GatewayConfig(origin=_origin(cfg), max_landmarks=8, sysids=(1, 2)))
    _run(gw, msgs)
    z = [0.0] * 16
    bad_chunk = m.MAVLink_swarm_peer_report_message(300, 1, 3, 2, 1, [0] * 16, z, z, z)
    far_ids = m.MAVLink_swarm_peer_report_message(300, 0, 0, 1, 2, [9, 500] + [0] * 14, z, z, z)
    for msg in (bad_chunk, far_ids):
        data = bytes(msg.pack(m.MAVLink(None, srcSystem=1, srcComponent=1)))
        for d in Decoder().feed(data, datagram=True):
            gw.handle(d, 0.31)
    assert not gw.poll(0.35) and gw.poll(0.45)  # overdue after its tick (vehicle 2 never reported it): fused without a message
    assert gw.counters["chunks_bad"] == 1
    assert gw.counters["claims_unknown_entity"] == 2


def test_config_errors_name_the_field():
    for kw, word in [({"defense": "nope"}, "defense"), ({"max_report_age_s": 0}, "max_report_age_s"),
                     ({"sysids": (0,)}, "sysids"), ({"origin": (1, 2)}, "origin"), ({"origin": (100.0, 0, 0)}, "origin"),
                     ({"residual_alarm": math.nan}, "residual_alarm"), ({"max_landmarks": -1}, "max_landmarks"),
                     ({"kernels": "yes"}, "kernels")]:
        with pytest.raises(ValueError, match=word):
            GatewayConfig(**kw)
    with pytest.raises(ValueError, match="gateway.colour"):
        gateway_config_from_dict({"colour": 1})
    assert gateway_config_from_dict({"sysids": [2, 1], "defense": "krum"}).sysids == (1, 2)
    from bridge.demo import DemoConfig
    from bridge.fly import FlyConfig
    from bridge.gateway import config_from_dict

    with pytest.raises(ValueError, match="fly.speed"):
        config_from_dict(FlyConfig, {"speed": 3}, "fly")
    with pytest.raises(ValueError, match="FlyConfig.command_retries"):
        FlyConfig(command_retries=0)
    with pytest.raises(ValueError, match="DemoConfig.malicious"):
        DemoConfig(vehicles=3, malicious=3)
    assert DemoConfig(vehicles=5).malicious == 2 and len(DemoConfig(vehicles=5, seed=4).liars()) == 2
    with pytest.raises(ValueError, match="beta"):
        Gateway(GatewayConfig(defense="geomed_su", defense_params={"beta": -1}))


def test_stream_requester_asks_each_vehicle_until_its_streams_flow():
    from bridge.gateway import StreamRequester

    cfg = SitlConfig(n_vehicles=2, autopilot="ardupilot")
    sw = Swarm(cfg)
    req = StreamRequester(position_hz=5.0, home_hz=0.5, retry_s=1.0, tries=3)
    enc = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(2)]
    sent: list[tuple[float, int, int]] = []  # (t, sysid, requested message id)

    def deliver(i, msg, t):
        data = bytes(msg.pack(enc[i]))
        for d in Decoder().feed(data, datagram=True):
            req.handle(d, t)

    def tick(t):
        out = req.tick(t)
        sent.extend((t, s, int(o.param1)) for s, o in out)
        return out

    for i in range(2):
        deliver(i, sw.vehicles[i].heartbeat(), 0.0)
    out = tick(0.0)
    assert len(out) == 4 and {o[1].command for o in out} == {m.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert not tick(0.5)  # waits retry_s
    # vehicle 1 answers (the SITL's own state machine), vehicle 2 stays silent
    gcs = m.MAVLink(None, srcSystem=255, srcComponent=190)
    for sysid, msg in out:
        if sysid == 1:
            wire = Decoder(own_sysid=0).feed(bytes(msg.pack(gcs)), datagram=True)[0]
            for reply in sw.handle(0, wire, 0.1):
                deliver(0, reply, 0.1)
    assert sw.vehicles[0].interval(m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) == pytest.approx(0.2)
    assert req.counters["requests_acked"] == 2
    # vehicle 1's streams start: its requests are done (an ACK alone is not: the stream must flow)
    deliver(0, m.MAVLink_global_position_int_message(300, 473977420, 85455940, 490000, 2000, 0, 0, 0, 0), 0.3)
    deliver(0, m.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0), 0.3)
    assert req.counters["streams_started"] == 2 and {k[0] for k in req.pending} == {2}
    # an ACK from vehicle 2 (e.g. of fly's own GPS_RAW_INT request) never cancels a request: counted, asked until it flows
    deliver(1, m.MAVLink_command_ack_message(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAV_RESULT_ACCEPTED), 0.4)
    assert req.counters["requests_acked"] == 3 and len(req.pending) == 2
    for k in range(1, 80):
        tick(0.1 * k)
    assert not req.pending
    assert [(s, w) for _, s, w in sent if s == 1] == [(1, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT), (1, m.MAVLINK_MSG_ID_HOME_POSITION)]
    per = {w: [t for t, s, w_ in sent if s == 2 and w_ == w] for w in (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_HOME_POSITION)}
    assert all(len(ts) == 3 for ts in per.values()), per  # 3 tries for the silent vehicle's every stream
