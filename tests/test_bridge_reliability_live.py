"""The gateway's issue-10 probes over real loopback sockets: the project's SITL (PX4 flavour, UDP) talking to the
Edge, and a hostile pymavlink peer on its own socket. Socket-free versions of each probe (with exact equality
against a clean run) are in test_bridge_reliability.py; the fly fail-safes in test_bridge_failsafe.py and
test_bridge_commands.py.

Waits are bounded and nothing is asserted on wall-clock progress: the figures compared are fused estimates vs the
SITL's truth log, counters and verdicts.
"""

import asyncio
import dataclasses
import math
import re
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.demo import consensus_errors, read_truth
from bridge.gateway import Edge, Gateway, GatewayConfig, StreamRequester
from bridge.links import dialect
from sim.attacks import AttackConfig, CollusionAttack, ReplacementAttack
from sim.sitl import SitlConfig, SitlThread
from sim.sitl.geo import geodetic_to_ned

m = dialect()
LMS = ((8.0, 1.0, -2.5), (-6.0, 6.0, -2.5), (1.0, -7.0, -2.5))
HOME = SitlConfig()


class Rogue:
    """A hostile peer: pymavlink on its own UDP socket, sending as any sysid it likes."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250, source_component=1, dialect="swarmguard")
        self.sent = 0

    def send(self, sysid: int, msg, compid: int = 1) -> None:
        self.conn.mav.srcSystem, self.conn.mav.srcComponent = sysid, compid
        self.conn.mav.send(msg)
        self.sent += 1

    def close(self) -> None:
        self.conn.close()


def _fly_gateway(gcfg: GatewayConfig, scfg_kw: dict, seconds: float, rogue_fn=None, before_sitl=None, tmp_path=None):
    """Run the Edge (gateway + StreamRequester) against a SITL thread for ``seconds``; ``rogue_fn(rogue, sitl, stop)``
    runs on a thread meanwhile; ``before_sitl(rogue)`` before the SITL starts. -> (edge, truth rows, header, rogue)."""
    truth = str(tmp_path / "truth.jsonl")

    async def main():
        gw = Gateway(gcfg)
        edge = Edge(["udpin://127.0.0.1:0"], gw, controllers=[StreamRequester(sysids=gcfg.sysids)])
        edge.keep_cycles = True
        await edge.start()
        port = edge.links[0].local_port
        rogue = Rogue(port)
        loop = asyncio.get_running_loop()
        if before_sitl is not None:
            await loop.run_in_executor(None, before_sitl, rogue)
            await asyncio.sleep(0.3)
        scfg = SitlConfig(udp_remote_base=port, udp_remote_stride=0, udp_local_base=0, truth_log=truth, landmarks_ned_m=LMS, **scfg_kw)
        stop = threading.Event()
        with SitlThread(scfg) as sitl:
            th = None
            if rogue_fn is not None:
                th = threading.Thread(target=rogue_fn, args=(rogue, sitl, stop), daemon=True)
                th.start()
            try:
                await asyncio.wait_for(edge.run(duration_s=seconds), seconds + 30)
            finally:
                stop.set()
                if th is not None:
                    th.join(10)
        rogue.close()
        return edge, rogue

    edge, rogue = asyncio.run(main())
    header, t_s, pos = read_truth(truth)
    # the truth log is in the SITL's frame (NED from its home): move the estimates there from the gateway's frame
    shift = np.array(geodetic_to_ned(*edge.gateway.origin, HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m))
    moved = [dataclasses.replace(c, fused=c.fused + shift, baseline=None if c.baseline is None else c.baseline + shift) for c in edge.cycles]
    return edge, consensus_errors(moved, header, t_s, pos), rogue


def _named(cy):
    return {s for s, f in zip(cy.sysids, cy.suspects) if f}


def _sim_ms(sitl) -> int:
    return sitl.call(lambda srv: srv.swarm.boot_ms())


def test_hostile_peer_on_loopback(tmp_path):
    """Sends, from a pymavlink peer on its own socket, while 3 honest SITL vehicles and one liar (sysid 4, every
    report replaced by a point 10,000 km away) talk to the gateway (no roster, no configured origin):
    a forged GLOBAL_POSITION_INT from sysid 1 and from sysid 99 before the swarm is heard; then, once the swarm is
    established, four invented sysids (10-13) that behave like vehicles (HEARTBEAT, position, reports on the swarm's clock claiming everyone 30 m off);
    junk chunks with honest sysid 2 (n_chunks 255, chunk past n_chunks, a bad count).
    Holds: the origin is a SITL vehicle's home, not the forgery; the inventions are never admitted; vehicle 2's
    reports are not disturbed; the absurd claims are dropped and counted; the liar alone is named; the honest
    vehicles' fused estimates stay on the truth."""
    def forge(rogue):
        for s in (1, 99):
            rogue.send(s, m.MAVLink_global_position_int_message(0, 477_000_000, 85_000_000, 400_000, 0, 0, 0, 0, 0))

    def attack(rogue, sitl, stop):
        z = [0.0] * 16
        k = 0
        stop.wait(3.0)  # an established swarm (without a roster, vehicles there from the start are admitted by behaviour)
        while not stop.is_set():
            tb = _sim_ms(sitl)
            for j, s in enumerate((10, 11, 12, 13)):
                if k % 10 == 0:
                    rogue.send(s, m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))
                rogue.send(s, m.MAVLink_global_position_int_message(tb, 473_978_000 + 100 * j, 85_456_000, 488_000, 0, 0, 0, 0, 0))
                rogue.send(s, m.MAVLink_swarm_peer_report_message(tb, 0, 0, 1, 4, [1, 2, 3, s] + [0] * 12, [30.0] * 16, z, z))
            for junk in (m.MAVLink_swarm_peer_report_message(tb, 0, 0, 255, 16, [1] * 16, z, z, z),
                         m.MAVLink_swarm_peer_report_message(tb, 0, 5, 2, 4, [1] * 16, z, z, z),
                         m.MAVLink_swarm_peer_report_message(tb, 0, 0, 3, 9, [1] * 16, z, z, z)):
                rogue.send(2, junk)
            k += 1
            stop.wait(0.1)

    atk = AttackConfig(ReplacementAttack(value=(1e6, 1e6)), malicious=(3,))
    edge, rows, rogue = _fly_gateway(GatewayConfig(admit_after_s=1.0), dict(n_vehicles=4, byzantine=(4,), attack=atk, speedup=1.0),
                                     10.0, rogue_fn=attack, before_sitl=forge, tmp_path=tmp_path)
    gw = edge.gateway
    c = gw.counters
    assert re.search(r"of sysid ([1-4])\b", gw.origin_source), gw.origin_source  # a SITL vehicle's home or post-fix position
    assert np.linalg.norm(geodetic_to_ned(*gw.origin, HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)) < 5.0
    assert gw.members() == (1, 2, 3, 4) and all(gw.vehicles[s].state == "candidate" for s in (10, 11, 12, 13))
    # the junk chunks claim honest sysid 2 from the rogue's socket: the links' identity registry refuses them
    # (sysid 2 is bound to the SITL's source) before they reach the gateway; the gateway-level junk handling (same
    # sysid, same source) is pinned socket-free in test_bridge_reliability.py
    lc = edge.counters()
    assert lc["drop_identity_conflict"] >= 20 and lc["drop_unbound"] >= 2  # the two forged positions came before any HEARTBEAT
    assert any(e.kind == "conflict" and e.sysid == 2 for e in edge.identity.events)
    assert c["claims_too_far"] >= 50 and c["messages_bad"] == 0 and edge.errors == 0
    cycles = [cy for cy in edge.cycles if len(cy.sysids) == 4]
    assert len(cycles) > 20
    assert all(_named(cy) <= {4} for cy in edge.cycles) and _named(cycles[-1]) == {4}
    assert all(cy.trusted for cy in cycles)
    err = [r["err_defense_m"] for r in rows if r["sysid"] != 4 and r["cycle"] >= len(edge.cycles) // 4]
    assert rogue.sent > 100 and len(err) > 30 and np.median(err) < 0.05, np.median(err)
    s = gw.summary()
    assert s["verdict"]["trustworthy_majority"] is True and [x["sysid"] for x in s["suspects"]] == [4]
    assert {v["sysid"]: v["state"] for v in s["vehicles"]}[10] == "candidate"


def test_colluding_majority_over_loopback_says_no_trustworthy_majority(tmp_path):
    """Sends: 5 SITL vehicles, 3 of them (60 %) colluding (every claim shifted by the same 30 m). Holds: the gateway
    says "no trustworthy majority" (live and in the summary) and never names an honest vehicle; with 2 of 5 (40 %)
    colluding it names exactly them and every cycle has a trustworthy majority."""
    origin = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)
    for liars, want_trusted in (((2, 3, 4), False), ((2, 3), True)):
        atk = AttackConfig(CollusionAttack(magnitude=3.0), malicious=tuple(s - 1 for s in liars))
        edge, rows, _ = _fly_gateway(GatewayConfig(origin=origin, sysids=(1, 2, 3, 4, 5)),
                                     dict(n_vehicles=5, byzantine=liars, attack=atk, speedup=1.0), 5.0, tmp_path=tmp_path)
        cycles = edge.cycles[3:]
        honest = {1, 2, 3, 4, 5} - set(liars)
        assert len(cycles) > 10
        assert all(not (_named(cy) & honest) for cy in edge.cycles)
        if want_trusted:
            assert all(cy.trusted for cy in cycles) and _named(cycles[-1]) == set(liars)
            err = [r["err_defense_m"] for r in rows if r["sysid"] in honest and r["cycle"] >= 3]
            assert np.median(err) < 0.05
        else:
            assert sum(not cy.trusted for cy in cycles) >= 0.9 * len(cycles)
            s = edge.gateway.summary()
            assert s["verdict"]["trustworthy_majority"] is False and "no trustworthy majority" in s["verdict"]["reason"]
            assert s["suspects"] == []


def test_ardupilot_style_traffic_crafted_with_pymavlink_over_loopback():
    """Sends (pymavlink, on a real socket, as an ArduCopter would): HEARTBEAT, GLOBAL_POSITION_INT all zeros and
    GPS_RAW_INT fix_type 1 before the fix, then fix_type 3, a HOME_POSITION with q = four NaNs, real positions.
    Holds: no position and no origin from the zeros; the home is not dropped for its NaN q: it is the origin; the
    vehicle's position is then where it is relative to that home."""
    home = (-353_632_610, 1_491_652_300, 584_000)
    nan = math.nan

    async def main():
        gw = Gateway(GatewayConfig(sysids=(1,)))
        edge = Edge(["udpin://127.0.0.1:0"], gw)
        await edge.start()
        rogue = Rogue(edge.links[0].local_port)
        loop = asyncio.get_running_loop()

        def ardupilot():
            ap = m.MAV_AUTOPILOT_ARDUPILOTMEGA
            for k in range(8):
                rogue.send(1, m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, ap, 0, 0, 3, 3))
                rogue.send(1, m.MAVLink_gps_raw_int_message(k * 100_000, 1, 0, 0, 0, 65535, 65535, 0, 65535, 0))
                rogue.send(1, m.MAVLink_global_position_int_message(k * 100, 0, 0, 0, 0, 0, 0, 0, 65535))
                time.sleep(0.02)
            rogue.send(1, m.MAVLink_gps_raw_int_message(900_000, 3, home[0], home[1], home[2], 100, 100, 0, 65535, 10))
            rogue.send(1, m.MAVLink_home_position_message(home[0], home[1], home[2], 0.0, 0.0, 0.0, [nan] * 4, nan, nan, nan, 0))
            for k in range(5):
                rogue.send(1, m.MAVLink_global_position_int_message(1000 + 100 * k, home[0] + 180, home[1], home[2] - 2000, 2000, 0, 0, 0, 0))
                time.sleep(0.02)

        run = asyncio.ensure_future(edge.run())
        await loop.run_in_executor(None, ardupilot)
        for _ in range(100):
            if gw.counters["positions"] >= 5:
                break
            await asyncio.sleep(0.05)
        edge.close()
        run.cancel()
        rogue.close()
        return gw

    gw = asyncio.run(asyncio.wait_for(main(), 30))
    c = gw.counters
    assert c["positions_no_fix"] == 8 and c["homes"] == 1 and c["positions"] == 5 and c["messages_bad"] == 0
    assert gw.origin == pytest.approx((-35.363261, 149.16523, 584.0)) and gw.origin_source == "HOME_POSITION of sysid 1"
    assert gw.vehicles[1].pos_ned_m == pytest.approx([2.0, 0.0, 2.0], abs=0.02)


def test_spoofed_sysid_is_stopped_by_the_link_identity_registry(tmp_path):
    """Sends: a second source claiming honest sysid 2 (HEARTBEAT, a position 1 km off, reports claiming everyone
    40 m off) while the real vehicle 2 talks. Holds (with the links' identity registry, ``edge.identity``): the
    spoofer is an identity conflict, counted and listed in the summary, never fused; the real vehicle 2 is never
    named. Skipped while the links have no identity registry (bridge/identity.py, the wire branch)."""
    probe = Edge(["udpin://127.0.0.1:0"], Gateway(GatewayConfig()))
    if getattr(probe, "identity", None) is None:
        pytest.skip("the links have no identity registry yet (edge.identity): the gateway alone cannot tell two sources apart")
    origin = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)

    def spoof(rogue, sitl, stop):
        z = [0.0] * 16
        while not stop.is_set():
            tb = _sim_ms(sitl)
            rogue.send(2, m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))
            rogue.send(2, m.MAVLink_global_position_int_message(tb, 473_987_000, 85_456_000, 488_000, 0, 0, 0, 0, 0))
            rogue.send(2, m.MAVLink_swarm_peer_report_message(tb, 0, 0, 1, 3, [1, 2, 3] + [0] * 13, [40.0] * 16, z, z))
            stop.wait(0.1)

    edge, rows, _ = _fly_gateway(GatewayConfig(origin=origin, sysids=(1, 2, 3)), dict(n_vehicles=3, speedup=1.0), 5.0,
                                 rogue_fn=spoof, tmp_path=tmp_path)
    s = edge.gateway.summary(identity=edge.identity)
    assert s["identity"]["available"] and s["identity"]["conflicts"]
    assert all(not _named(cy) for cy in edge.cycles)
    err = [r["err_defense_m"] for r in rows if r["cycle"] >= 3]
    assert err and np.median(err) < 0.05
