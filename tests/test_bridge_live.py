"""The gateway and the policy loop on real MAVLink bytes over loopback against the project's SITL.

One flight (module fixture): 5 PX4-flavour vehicles, sysids 2 and 4 Byzantine
(40 %) under the paper's bias N(500, 1000) per coordinate, in scenario units x
world_scale_m = 10 (a 5 km mean offset), the gateway (geomed_su, baseline mean)
on one shared UDP port, the scripted go-to-landmark policy flying everyone, a
.tlog of the traffic, and junk packets thrown at the gateway's port meanwhile.
Truth comes from the SITL's truth log only.

Tolerances: honest vehicles' fused estimates of every entity are within 0.05 m
of the truth in the median cycle and 0.5 m in 95 % of cycles (residual error:
1 cm GLOBAL_POSITION_INT quantisation, float32 offsets, velocity extrapolation
to the report time); plain averaging of the same reports is > 1 km off.
"""

import asyncio
import socket

import numpy as np
import pytest

from bridge.demo import consensus_errors, read_truth
from bridge.fly import FlightController, FlyConfig, ScriptedPolicy
from bridge.gateway import Edge, Gateway, GatewayConfig, StreamRequester
from bridge.links import dialect
from bridge.replay import TlogWriter, plot_cycles, replay, write_cycles_csv
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import SitlConfig, SitlThread

# xdist (`--dist loadgroup`): this module's tests on one worker, so that its module fixture (`flight`, one SITL flight of ~6 CPU-s) runs once, not on
# every worker that takes one of them
pytestmark = pytest.mark.xdist_group("bridge_live")

m = dialect()
LIARS = (2, 4)
N = 5
HOME = SitlConfig()
ORIGIN = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)
LANDMARKS = ((8.0, 1.0, -2.5), (-6.0, 6.0, -2.5), (1.0, -7.0, -2.5), (-4.0, -4.0, -2.5), (5.0, 7.0, -2.5))
SPEEDUP = 2.0
# the flight ends on simulated progress, not on the wall clock: once the fused cycles reach SIM_HORIZON_S of the
# vehicles' time and MIN_CYCLES cycles were fused (on a loaded machine the same flight just takes longer), bounded by
# WALL_LIMIT_S
SIM_HORIZON_S = 24.0  # s of the vehicles' time (takeoff, then flight to the landmarks)
MIN_CYCLES = 60
WALL_LIMIT_S = 150.0


def _gw_cfg():
    # a claim bound above the paper's 5 km bias, so that the attack reaches both fusions (the bound itself, which
    # drops most of these lies by default, is tested in test_bridge_reliability)
    return GatewayConfig(defense="geomed_su", origin=ORIGIN, sysids=tuple(range(1, N + 1)), max_claim_distance_m=1e6)


def _junk(port: int, stop_after: int = 40) -> dict:
    """Throw malformed / CRC-bad / unknown-sysid / NaN / truncated packets at the gateway."""
    enc1 = m.MAVLink(None, srcSystem=1, srcComponent=1)
    enc77 = m.MAVLink(None, srcSystem=77, srcComponent=1)
    good_gpi = bytes(m.MAVLink_global_position_int_message(1, 0, 0, 0, 0, 0, 0, 0, 0).pack(enc1))
    bad_crc = bytearray(good_gpi)
    bad_crc[-2] ^= 0x5A
    nan_lpn = bytes(m.MAVLink_local_position_ned_message(1, float("nan"), 0, 0, 0, 0, 0).pack(enc1))
    n = [float("nan")] * 16
    nan_peer = bytes(m.MAVLink_swarm_peer_report_message(1, 0, 0, 1, 1, [1] * 16, n, n, n).pack(enc1))
    stranger = bytes(m.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(enc77))
    kinds = {"malformed": b"\x13\x37not mavlink at all", "bad_crc": bytes(bad_crc), "nan": nan_lpn, "nan_peer": nan_peer,
             "unknown_sysid": stranger, "truncated": good_gpi[:9]}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(stop_after):
            for data in kinds.values():
                s.sendto(data, ("127.0.0.1", port))
    return {k: stop_after for k in kinds}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    out = tmp_path_factory.mktemp("live")

    async def main():
        gw = Gateway(_gw_cfg())
        # fail-safe timeouts (controller wall clock) above a loaded machine's scheduling stalls: this flight is about
        # the policy loop and the fusion; the fail-safes themselves are tested in test_bridge_failsafe
        fcfg = FlyConfig(time_scale=SPEEDUP, telemetry_timeout_s=2.0, fusion_timeout_s=2.0)
        ctl = FlightController(gw, ScriptedPolicy(fcfg), fcfg)
        rec = TlogWriter(out / "live.tlog")
        req = StreamRequester()
        edge = Edge(["udpin://127.0.0.1:0"], gw, controllers=[req, ctl], recorder=rec)
        edge.keep_cycles = True
        done = asyncio.Event()

        def on_cycle(cy):
            if len(edge.cycles) >= MIN_CYCLES and cy.time_boot_ms >= 1000 * SIM_HORIZON_S:
                done.set()

        edge.on_cycle = on_cycle
        await edge.start()
        port = edge.links[0].local_port
        scfg = SitlConfig(n_vehicles=N, speedup=SPEEDUP, udp_remote_base=port, udp_remote_stride=0, udp_local_base=0,
                          byzantine=LIARS, attack=AttackConfig(BiasAttack(500.0, 1000.0), malicious=tuple(s - 1 for s in LIARS)),
                          landmarks_ned_m=LANDMARKS, truth_log=str(out / "truth.jsonl"), seed=3)
        with SitlThread(scfg):
            loop = asyncio.get_running_loop()
            run = asyncio.ensure_future(edge.run(done, duration_s=WALL_LIMIT_S))
            await asyncio.sleep(1.0)
            sent = await loop.run_in_executor(None, _junk, port)
            await asyncio.wait_for(run, WALL_LIMIT_S + 20)
        rec.close()
        return edge, ctl, sent, req

    edge, ctl, sent, req = asyncio.run(main())
    header, t_s, pos = read_truth(out / "truth.jsonl")
    return {"edge": edge, "ctl": ctl, "sent": sent, "req": req, "out": out, "header": header, "t_s": t_s, "pos": pos,
            "rows": consensus_errors(edge.cycles, header, t_s, pos)}


def test_fused_estimates_match_truth_with_40pct_liars_while_mean_is_far_off(flight):
    rows = [r for r in flight["rows"] if not r["byzantine"]]
    assert len(rows) > 3 * 20, "too few fused cycles were matched to the truth log"
    err = np.array([r["err_defense_m"] for r in rows])
    mean_err = np.array([r["err_mean_m"] for r in rows])
    # skip the first cycles (vehicles' first reports may arrive before their positions)
    err, mean_err = err[len(err) // 10:], mean_err[len(mean_err) // 10:]
    assert np.median(err) < 0.05, np.median(err)
    assert np.quantile(err, 0.95) < 0.5, np.quantile(err, 0.95)
    assert np.median(mean_err) > 1000.0, np.median(mean_err)


def test_suspects_named_are_the_liars(flight):
    last = flight["edge"].gateway.last
    named = tuple(s for s, f in zip(last.sysids, last.suspects) if f)
    assert named == LIARS
    honest = [i for i, s in enumerate(last.sysids) if s not in LIARS]
    liars = [i for i, s in enumerate(last.sysids) if s in LIARS]
    assert last.scores[liars].min() > 100 * max(1.0, last.scores[honest].max())


def test_junk_packets_are_counted_not_crashing(flight):
    c = flight["edge"].counters()
    n = flight["sent"]["malformed"]
    assert c["drop_bad_crc"] >= n
    assert c["drop_malformed"] >= n
    assert c["drop_unknown_sysid"] >= n
    # the NaN packets claim sysid 1 from another source than vehicle 1's: identity conflicts, never fused
    assert c["drop_identity_conflict"] >= 2 * n and c["identity_conflicts"] >= 1
    assert c["drop_truncated"] >= n
    assert c["edge_errors"] == 0
    assert c["gateway_cycles"] > 20  # the gateway kept fusing through it


def test_policy_loop_moves_honest_vehicles_to_their_landmarks(flight):
    ctl, pos = flight["ctl"], flight["pos"]
    assert all(ctl.phase(s) == "fly" for s in range(1, N + 1)), ({s: ctl.phase(s) for s in range(1, N + 1)}, list(ctl.events)[-6:])
    assert ctl.counters["setpoints_sent"] > 50 and ctl.counters["vehicles_failed"] == 0 and ctl.counters["reengaged"] == 0
    # every vehicle's position and home streams flow (the PX4 flavour streams them unasked: done at the first message)
    assert flight["req"].counters["streams_started"] == 2 * N and not flight["req"].pending
    lm = np.asarray(LANDMARKS)
    assigned = ctl.policy.assigned  # sysid -> landmark id (= its index in LANDMARKS) of the last evaluation
    for s in range(1, N + 1):
        if s in LIARS:
            continue
        a = assigned[s]  # the landmark it flies to (the greedy assignment; not always its nearest at the start)
        d0 = np.linalg.norm(lm[a, :2] - pos[0, s - 1, :2])
        d1 = np.linalg.norm(lm[a, :2] - pos[-1, s - 1, :2])
        assert d1 < 0.5 * d0 or d1 < 0.5, (s, a, d0, d1, list(ctl.events)[-6:])
        assert -pos[-1, s - 1, 2] > 2.0  # flying at the takeoff altitude


def test_replay_of_the_tlog_reproduces_the_live_estimates(flight, tmp_path):
    live = flight["edge"].cycles
    res = replay(flight["out"] / "live.tlog", _gw_cfg())
    assert res.counters["own_packets"] > 0  # what the bridge sent is in the log too, and skipped
    assert len(res.cycles) == len(live)
    for a, b in zip(live, res.cycles):
        assert a.sysids == b.sysids and a.entities == b.entities and a.time_boot_ms == b.time_boot_ms
        np.testing.assert_array_equal(a.reports, b.reports)
        np.testing.assert_array_equal(a.fused, b.fused)
        np.testing.assert_array_equal(a.suspects, b.suspects)
    csv_path = write_cycles_csv(res.cycles, tmp_path / "r.csv")
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("cycle,t_s,receiver,entity") and len(lines) == 1 + sum(len(c.sysids) * len(c.entities) for c in res.cycles)
    assert plot_cycles(res.cycles, tmp_path / "r.png").stat().st_size > 10_000


def test_a_tlog_link_through_the_edge_gives_the_same_estimates(flight):
    """A .tlog opened as a link (played at once) drives the Edge like the live sockets did."""
    gw = Gateway(_gw_cfg())
    edge = Edge([str(flight["out"] / "live.tlog")], gw, tlog_speed=0.0)
    edge.keep_cycles = True
    asyncio.run(asyncio.wait_for(edge.run(duration_s=60.0), 90))
    live = flight["edge"].cycles
    assert edge.links[0].finished and len(edge.cycles) == len(live)
    np.testing.assert_array_equal(edge.cycles[-1].fused, live[-1].fused)
    assert not edge.send(1, m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # read-only


def test_replay_pacing_follows_the_log_clock(flight):
    """With a fake clock: the replay sleeps until each record is due at log time / speed."""
    from bridge.replay import read_tlog

    recs = read_tlog(flight["out"] / "live.tlog")[:300]
    span_s = (recs[-1][0] - recs[0][0]) / 1e6
    clock = [0.0]

    def sleep(dt):
        assert dt > 0
        clock[0] += dt

    res = replay(flight["out"] / "live.tlog", _gw_cfg(), speed=2.0, max_records=300, clock=lambda: clock[0], sleep=sleep)
    fast = replay(flight["out"] / "live.tlog", _gw_cfg(), speed=0.0, max_records=300)
    assert res.counters["records"] == 300 and len(res.cycles) == len(fast.cycles)
    assert res.wall_s == pytest.approx(span_s / 2.0, rel=1e-6)
    with pytest.raises(ValueError, match="speed"):
        replay(flight["out"] / "live.tlog", _gw_cfg(), speed=-1.0)


def test_one_cycle_per_report_tick_with_real_sockets_and_replay(flight):
    """K report ticks in -> K fused cycles out over real sockets (and so in the replay, which reproduces them): read
    independently from the tlog (pymavlink), every tick with a report has exactly one cycle, in order; every report
    of a cycle is that tick's (every kind of it); a report missing from its tick's cycle is one the gateway counted as
    late (one per kind: ``reports_late`` counts complete reports of one entity kind, like ``reports_complete``)."""
    from bridge.replay import read_tlog
    from bridge_harness import raw_decode
    from test_bridge_cycles import expected_reports

    recs = read_tlog(flight["out"] / "live.tlog")
    msgs = [(t / 1e6, x) for t, pkt in recs for x in raw_decode(pkt) if x.get_srcSystem() != 255 and x.get_srcComponent() == 1]
    ref = expected_reports(msgs, ORIGIN)
    cycles = flight["edge"].cycles
    # the junk thrown at the port (sysid 1, time_boot_ms 1: no position of that time) is nobody's tick
    ref = {k: v for k, v in ref.items() if k[1] != 1}
    ticks = sorted({t for (_, t) in ref})
    assert [cy.time_boot_ms for cy in cycles] == ticks and len(ticks) > 10
    missing = 0
    for cy in cycles:
        ei = cy.entity_index()
        for r, s in enumerate(cy.sysids):
            want = ref.get((s, cy.time_boot_ms))
            if not cy.mask[r]:  # each kind of its report (vehicles, landmarks) is a report the gateway counts late
                missing += 0 if want is None else len({kind for kind, _ in want})
                continue
            assert want is not None
            for e, p in want.items():
                if e in ei:
                    np.testing.assert_allclose(cy.reports[r, ei[e]], p, atol=1e-6, rtol=0)
    assert missing == flight["edge"].gateway.counters["reports_late"]
