"""The companion-computer emulator (bridge/companion.py) and the gateway's companion links (bridge/identity.py).

Real sockets: the project's SITL in both flavours with its own peer reports off (``peer_report_rate_hz=0``, like a
real autopilot), ``Companion`` reading the vehicles' positions on a second link (ArduPilot: another TCP client of
5760+10i; PX4: the GCS link) and sending their reports to the gateway's ``?companion`` link, ``fly`` with the
scripted policy on the autopilot links. The flight ends on the vehicles' simulated time (bounded wall limit).
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import numpy as np
import pytest

from bridge.companion import Companion, CompanionConfig, CompanionEdge
from bridge.decode import Decoder, dialect
from bridge.fly import FlightController, FlyConfig, ScriptedPolicy
from bridge.gateway import Edge, Gateway, GatewayConfig, StreamRequester
from bridge.identity import COMPANION_MSGIDS, IdentityRegistry
from bridge.links import LinkError, parse_url
from sim.sitl import SitlConfig, SitlThread, Swarm

m = dialect()
HOME = SitlConfig()
ORIGIN = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)
N = 3
LIAR = 2
LANDMARKS = ((9.0, 2.0, -2.5), (-7.0, 6.0, -2.5), (2.0, -8.0, -2.5))
ATTACK = {"model": "bias", "mu": 3.0, "sigma": 0.5}  # scenario units x 10 m: a ~30 m lie
SPEEDUP = 2.0
SIM_HORIZON_S = 26.0
MIN_CYCLES = 60
WALL_LIMIT_S = 180.0


def test_companion_msgids_are_the_dialects():
    assert COMPANION_MSGIDS == {m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_SWARM_PEER_REPORT}


# ---- identity: a companion component on a declared companion link ------------------------------------------------
A, C, X = ("udpin://127.0.0.1:14540", ("127.0.0.1", 14580)), ("udpin://127.0.0.1:14600", ("127.0.0.1", 5000)), \
    ("udpin://127.0.0.1:14700", ("127.0.0.1", 6000))
PEER = m.MAVLINK_MSG_ID_SWARM_PEER_REPORT
GPI = m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT


def test_companion_link_admits_the_vehicles_companion_and_nothing_else():
    reg = IdentityRegistry((1, 2))
    reg.allow_companions(C[0])
    assert reg.admit(1, 191, C, 0.0, 0) == "unbound"  # the autopilot is not heard yet: nobody to speak for
    assert reg.admit(1, 1, A, 0.1, 0) is None  # the autopilot binds on its link
    assert reg.admit(1, 191, C, 0.2, PEER) == "unbound"  # the companion binds by its own HEARTBEAT first
    assert reg.admit(1, 191, C, 0.3, 0) is None
    assert reg.admit(1, 191, C, 0.4, PEER) is None
    assert reg.admit(1, 191, C, 0.5, GPI) == "companion_message"  # a companion never speaks for the autopilot's telemetry
    assert reg.admit(1, 1, C, 0.6, 0) == "identity_conflict"  # the autopilot's compid on the companion link: a spoofer
    assert reg.admit(1, 191, X, 0.7, 0) == "identity_conflict"  # compid 191 on an undeclared link: a spoofer
    C2 = (C[0], ("127.0.0.1", 5001))
    assert reg.admit(1, 191, C2, 0.8, 0) == "identity_conflict"  # a second companion source for sysid 1
    assert reg.admit(3, 1, A, 0.9, 0) == "not_in_roster" and reg.admit(3, 191, C, 0.9, 0) == "not_in_roster"
    assert reg.admit(1, 191, C, 12.0, PEER) == "unbound"  # the autopilot went silent: its companion is not heard either
    c = reg.counters
    assert c["companions_bound"] == 1 and c["companion_admitted"] == 2 and c["companion_refused"] == 1 and c["conflicts"] == 3
    assert reg.summary()["companions"]["1"]["compids"] == [191]


def test_without_a_companion_link_the_rules_are_unchanged():
    reg = IdentityRegistry()
    assert reg.admit(1, 1, A, 0.0, 0) is None
    assert reg.admit(1, 191, C, 0.1, 0) == "identity_conflict"
    assert reg.admit(1, 191, A, 0.2, PEER) is None  # a companion behind the autopilot's own link: that link's business


def test_companion_url_option():
    assert parse_url("udpin://127.0.0.1:14600?companion").companion
    assert not parse_url("udpin://127.0.0.1:14600").companion
    for bad in ("udpin://127.0.0.1:1?x", "udpin://127.0.0.1:1?", "file:///a.tlog?companion"):
        with pytest.raises(LinkError):
            parse_url(bad)


# ---- the sensing is the SITL's --------------------------------------------------------------------------------------
def _gpi(sysid: int, ned, tb: int):
    from sim.sitl.geo import ned_to_geodetic
    import torch

    lat, lon, alt = ned_to_geodetic(torch.tensor(ned, dtype=torch.float64), *ORIGIN)
    msg = m.MAVLink_global_position_int_message(tb, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(float(alt) * 1e3)),
                                                int(round(-ned[2] * 1e3)), 0, 0, 0, 0)
    return _wire(msg, sysid)


def _wire(msg, sysid, compid=1):
    enc = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    (out,) = Decoder().feed(bytes(msg.pack(enc)), datagram=True)
    return out


def _hb(sysid, compid=1, mav_type=None):
    return _wire(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR if mav_type is None else mav_type, 12, 0, 0, 4, 3), sysid, compid)


def test_reports_are_the_sitl_sensing_at_the_real_positions_with_sysids_and_stale_vehicles_left_out():
    pos = {1: (1.0, 2.0, -2.5), 3: (-4.0, 5.0, -3.0), 7: (6.0, -1.0, -2.0)}
    cfg = CompanionConfig(landmarks_ned_m=LANDMARKS, origin=ORIGIN, byzantine=(3,), attack=ATTACK, seed=5, max_age_s=1.0)
    comp = Companion(cfg)
    for s in pos:
        comp.handle(_hb(s), 0.0)
    comp.handle(_hb(9, compid=191, mav_type=m.MAV_TYPE_ONBOARD_CONTROLLER), 0.0)  # not an autopilot: ignored
    for s, p in pos.items():
        comp.handle(_gpi(s, p, 1000 + s), 0.5)
    comp.handle(_wire(m.MAVLink_global_position_int_message(5, 0, 0, 0, 0, 0, 0, 0, 0), 1), 0.5)  # no fix: counted, kept out
    got = comp.sense(0.6)
    # the same sensing, run by the SITL's own Swarm on the same positions (vehicle indices 0..2 = sysids 1, 3, 7)
    ref = Swarm(SitlConfig(n_vehicles=3, landmarks_ned_m=LANDMARKS, byzantine=(2,), seed=5,
                           attack=cfg._attack_for(3, (1,))), generator=__import__("torch").Generator().manual_seed(5))
    import torch

    ref.pos = torch.tensor([comp.tracks[s].pos_ned_m for s in (1, 3, 7)], dtype=torch.float64)
    want = ref.peer_reports(0.0)
    assert len(got) == len(want) == 6
    ids = {1: 1, 2: 3, 3: 7}
    for (s, g), (i, w) in zip(got, want):
        assert s == ids[i + 1] and g.time_boot_ms == 1000 + s
        assert g.entity_kind == w.entity_kind and g.count == w.count
        if g.entity_kind == m.SWARM_ENTITY_VEHICLE:
            assert list(g.ids[:g.count]) == [1, 3, 7]
        assert np.allclose(g.north_m[:g.count], w.north_m[:w.count]) and np.allclose(g.east_m[:g.count], w.east_m[:w.count])
    honest = [g for s, g in got if s == 1 and g.entity_kind == m.SWARM_ENTITY_LANDMARK][0]
    assert np.allclose(honest.north_m[:3], [lm[0] - comp.tracks[1].pos_ned_m[0] for lm in LANDMARKS], atol=0.05)
    liar = [g for s, g in got if s == 3 and g.entity_kind == m.SWARM_ENTITY_LANDMARK][0]
    assert not np.allclose(liar.north_m[:3], [lm[0] - comp.tracks[3].pos_ned_m[0] for lm in LANDMARKS], atol=1.0)
    assert comp.counters["positions_no_fix"] == 1 and comp.counters["telemetry_not_autopilot"] == 1
    # no new position since: nobody reports the same measurement twice
    assert comp.sense(0.7) == [] and comp.counters["reports_withheld_no_new_position"] == 3
    # sysid 7's position goes stale: it sends nothing and is in nobody's reports
    comp.handle(_gpi(1, pos[1], 2001), 1.2)
    comp.handle(_gpi(3, pos[3], 2003), 1.2)
    got = comp.sense(1.7)
    assert {s for s, _ in got} == {1, 3} and comp.stale == {7: 1}
    assert all(7 not in g.ids[:g.count] for _, g in got if g.entity_kind == m.SWARM_ENTITY_VEHICLE)
    assert all(g.count == 2 for _, g in got if g.entity_kind == m.SWARM_ENTITY_VEHICLE)


def _gpi_v(sysid, ned, tb, vel):
    msg = _gpi(sysid, ned, tb)
    msg.vx, msg.vy, msg.vz = (int(round(v * 100)) for v in vel)
    return msg


def test_vehicles_on_one_clock_get_one_stamp_per_tick_their_positions_moved_there():
    comp = Companion(CompanionConfig(origin=ORIGIN, landmarks_ned_m=LANDMARKS))
    for s in (1, 2, 3):
        comp.handle(_hb(s), 0.0)
    for k, tb in enumerate((100, 150, 200)):  # the SITL: every vehicle's position of one tick carries one stamp
        for s in (1, 2, 3):
            comp.handle(_gpi_v(s, (float(k), float(s), -2.5), tb, (0.0, 0.0, 0.0)), 0.1 * k)
    comp.handle(_gpi_v(1, (9.0, 1.0, -2.5), 260, (0.0, 0.0, 0.0)), 0.25)  # sysid 1's next position is in, the others' not yet
    comp.handle(_gpi_v(2, (2.0, 2.0, -2.5), 220, (10.0, 0.0, 0.0)), 0.25)  # sysid 2 out of phase, moving north at 10 m/s
    got = comp.sense(0.26)
    assert {g.time_boot_ms for _, g in got} == {260}  # one tick, one stamp: the group's latest
    veh = {s: g for s, g in got if g.entity_kind == m.SWARM_ENTITY_VEHICLE}
    # sysid 2 moved to 260 ms: 2 + 10 * 0.04 = 2.4 m north; sysid 1 is 9 - 2.4 = 6.6 m north of it
    assert veh[2].north_m[0] == pytest.approx(6.6, abs=0.05) and veh[2].north_m[2] == pytest.approx(-0.4, abs=0.05)
    comp.handle(_hb(4), 0.3)
    comp.handle(_gpi_v(4, (0.0, 4.0, -2.5), 77_777, (0.0, 0.0, 0.0)), 0.3)  # another autopilot, its own clock
    for s in (1, 2, 3):
        comp.handle(_gpi_v(s, (3.0, float(s), -2.5), 300, (0.0, 0.0, 0.0)), 0.3)
    got = comp.sense(0.31)
    assert {s: g.time_boot_ms for s, g in got} == {1: 300, 2: 300, 3: 300, 4: 77_777}


def test_with_a_key_every_packet_is_signed(tmp_path):
    import socket

    from bridge.signing import SigningPolicy, passphrase_to_key

    keyfile = tmp_path / "swarm.key"
    keyfile.write_text("companion-test\n")
    keyfile.chmod(0o600)
    policy = SigningPolicy.from_key_file(keyfile)
    comp = Companion(CompanionConfig(origin=ORIGIN, landmarks_ned_m=LANDMARKS, byzantine=(2,), attack=ATTACK))
    for s in (1, 2):
        comp.handle(_hb(s), 0.0)
        comp.handle(_gpi(s, (float(s), 0.0, -2.5), 500 + s), 0.1)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)

    async def main():
        cedge = CompanionEdge(["udpin://127.0.0.1:0"], comp, to=[f"udpout://127.0.0.1:{rx.getsockname()[1]}"], signing=policy)
        await cedge.start()
        try:
            return sum(cedge.send(dest, sysid, msg) for dest, sysid, msg in comp.tick(0.2) if dest == "to")
        finally:
            cedge.close()

    sent = asyncio.run(main())
    data = []
    try:
        for _ in range(sent):
            data.append(rx.recvfrom(65536)[0])
    finally:
        rx.close()
    assert sent == len(data) == 6  # 2 heartbeats + 2 reporters x (vehicles, landmarks)
    good = Decoder(signing=SigningPolicy(passphrase_to_key("companion-test")))
    got = [msg for d in data for msg in good.feed(d, datagram=True)]
    assert len(got) == 6 and good.counters["rx_signed"] == 6
    assert {(x.get_srcSystem(), x.get_srcComponent()) for x in got} == {(1, 191), (2, 191)}
    bad = Decoder(signing=SigningPolicy(passphrase_to_key("another key")))
    assert [msg for d in data for msg in bad.feed(d, datagram=True)] == [] and bad.counters["drop_bad_signature"] == 6


def test_config_errors_name_the_field():
    for kw, word in (({"report_rate_hz": 0}, "report_rate_hz"), ({"max_age_s": math.nan}, "max_age_s"), ({"byzantine": (0,)}, "byzantine"),
                     ({"sysids": (1, 2), "byzantine": (3,)}, "byzantine"), ({"origin": (99.0, 0.0, 0.0)}, "origin"),
                     ({"byzantine": (1,), "attack": {"model": "nope"}}, "model"), ({"compid": 0}, "compid")):
        with pytest.raises(ValueError, match=word):
            CompanionConfig(**kw)


def test_cli_bad_flags_and_urls_exit_2():
    from typer.testing import CliRunner

    from bridge.cli import app

    for args in (["bogus://x"], ["tcp://127.0.0.1:5760", "--report-rate", "0"], ["tcp://127.0.0.1:5760", "--byzantine", "2", "--attack", "nope"],
                 ["tcp://127.0.0.1:5760", "--to", "x.tlog"], ["tcp://127.0.0.1:5760", "--mission", "/nonexistent.plan"],
                 ["udpin://127.0.0.1:0?what"], ["tcp://127.0.0.1:5760", "--byzantine", "2-x"], ["tcp://127.0.0.1:5760", "--origin", "1,2"]):
        r = CliRunner().invoke(app, ["companion", *args])
        out = r.output + (r.stderr if r.stderr_bytes is not None else "")
        assert r.exit_code == 2, (args, out, r.exception)
        assert "error:" in out and "Traceback" not in out, (args, out)


def test_cli_ctrl_c_prints_one_interrupted_line_and_exits_130():
    import os
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "bridge.cli", "companion", "udpin://127.0.0.1:0", "--duration", "300"], stderr=subprocess.PIPE,
                         stdout=subprocess.DEVNULL, text=True, env=dict(os.environ, COLUMNS="200"))
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            lines.append(line)
            if "Ctrl-C to stop" in line or not line:
                break
        assert "Ctrl-C to stop" in lines[-1], lines
        p.send_signal(signal.SIGINT)
        rest = p.stderr.read()
        rc = p.wait(60)
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 130, rest
    assert rest.count("interrupted") == 1 and "Traceback" not in rest, rest


# ---- the whole loop on the project's SITL ---------------------------------------------------------------------------
def _fly(flavour: str, tmp_path) -> dict:
    async def main():
        gw = Gateway(GatewayConfig(defense="geomed_su", origin=ORIGIN, sysids=tuple(range(1, N + 1)), landmark_ids=(0, 1, 2)))
        fcfg = FlyConfig(time_scale=SPEEDUP, telemetry_timeout_s=2.0, fusion_timeout_s=2.0)
        ctl = FlightController(gw, ScriptedPolicy(fcfg), fcfg)
        comp = Companion(CompanionConfig(landmarks_ned_m=LANDMARKS, origin=ORIGIN, byzantine=(LIAR,), attack=ATTACK, seed=2,
                                         sysids=tuple(range(1, N + 1)), max_age_s=2.0))
        kw = dict(n_vehicles=N, autopilot=flavour, speedup=SPEEDUP, peer_report_rate_hz=0.0, landmarks_ned_m=LANDMARKS,
                  seed=3, tcp_base=0)
        done = asyncio.Event()
        box = {}

        def on_cycle(cy):
            if len(box["edge"].cycles) >= MIN_CYCLES and cy.time_boot_ms >= 1000 * SIM_HORIZON_S:
                done.set()

        async def gateway(urls):  # fly + gateway: the autopilot links and the companion link
            edge = box["edge"] = Edge(urls + ["udpin://127.0.0.1:0?companion"], gw, controllers=[StreamRequester(), ctl], on_cycle=on_cycle)
            edge.keep_cycles = True
            await edge.start()
            return edge

        if flavour == "px4":  # fly on the offboard links, the companion on the GCS links
            edge = await gateway(["udpin://127.0.0.1:0"])
            cedge = CompanionEdge(["udpin://127.0.0.1:0"], comp, to=[f"udpout://127.0.0.1:{edge.links[-1].local_port}"])
            await cedge.start()
            kw.update(udp_remote_base=edge.links[0].local_port, udp_remote_stride=0, udp_local_base=0, udp_gcs_local_base=0,
                      udp_gcs_remote_port=cedge.links[0].local_port)
        with SitlThread(SitlConfig(**kw)) as sitl:
            if flavour == "ardupilot":  # both are TCP clients of each vehicle
                urls = [f"tcp://127.0.0.1:{p}" for p in sitl.ports]
                edge = await gateway(urls)
                cedge = CompanionEdge(urls, comp, to=[f"udpout://127.0.0.1:{edge.links[-1].local_port}"])
                await cedge.start()
            stop_c = asyncio.Event()
            crun = asyncio.ensure_future(cedge.run(stop_c))
            await asyncio.wait_for(edge.run(done, duration_s=WALL_LIMIT_S), WALL_LIMIT_S + 20)
            stop_c.set()
            await asyncio.wait_for(crun, 10)
            sitl_counters = {**sitl.server.all_counters(), "report_cycles": sitl.server.swarm.report_cycles}
            # truth: the SITL's own state (its truth log records state only on its peer-report ticks, off here)
            pos = np.asarray([sitl.server.swarm.spawn.tolist(), sitl.call(lambda srv: srv.swarm.pos.tolist())])
        return edge, ctl, comp, cedge, sitl_counters, pos

    edge, ctl, comp, cedge, sc, pos = asyncio.run(main())
    return {"edge": edge, "ctl": ctl, "comp": comp, "cedge": cedge, "sitl": sc, "pos": pos}


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_companion_and_fly_on_the_sitl_without_its_peer_reports(flavour, tmp_path):
    r = _fly(flavour, tmp_path)
    edge, ctl, comp = r["edge"], r["ctl"], r["comp"]
    cycles = edge.cycles
    assert len(cycles) >= MIN_CYCLES and cycles[-1].time_boot_ms >= 1000 * SIM_HORIZON_S, (len(cycles), edge.counters())
    # the SITL sent no peer reports: every report fused came from the companion (compid 191) on the companion link
    assert r["sitl"]["tx_packets"] > 1000 and r["sitl"]["report_cycles"] == 0
    idc = edge.identity.counters
    assert idc["companions_bound"] == N and idc["companion_admitted"] > 100 and idc["conflicts"] == 0, idc
    assert comp.counters["reports_sent"] > 100 and comp.counters["positions"] > 100
    # the liar is named; the honest are not
    late = cycles[len(cycles) // 2:]
    named = [sum(bool(c.suspects[c.sysids.index(s)]) for c in late if s in c.sysids) / len(late) for s in range(1, N + 1)]
    assert named[LIAR - 1] > 0.8 and max(named[s - 1] for s in range(1, N + 1) if s != LIAR) < 0.2, named
    # honest vehicles approach their landmarks
    assert ctl.counters["vehicles_failed"] == 0 and all(ctl.phase(s) == "fly" for s in range(1, N + 1)), {s: ctl.phase(s) for s in range(1, N + 1)}
    lm, pos = np.asarray(LANDMARKS), r["pos"]
    for s in range(1, N + 1):
        if s == LIAR:
            continue
        a = ctl.policy.assigned[s]
        d0 = np.linalg.norm(lm[a, :2] - pos[0, s - 1, :2])
        d1 = np.linalg.norm(lm[a, :2] - pos[-1, s - 1, :2])
        assert d1 < 0.5 * d0 or d1 < 0.5, (s, a, d0, d1)
