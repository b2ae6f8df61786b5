"""Cycle semantics (issue 11): one fused cycle per report tick, holding exactly that tick's reports.

Checked against an independent reading of the same traffic (every complete report and the
reporter's own GLOBAL_POSITION_INT of that tick, turned into claims here), socket-free on the
SITL's real bytes: with a shared clock (the SITL), with lost reports and a vehicle that never
reports, and with vehicles whose boot clocks and phases differ (real companions). The same with
real sockets and with replay of the recorded tlog is in test_bridge_live.py.
"""

from collections import defaultdict

import numpy as np

from bridge.gateway import Gateway, GatewayConfig, report_latencies
from bridge_harness import GPI, ORIGIN, PEER, m, run, sitl_traffic
from sim.sitl import SitlConfig
from sim.sitl.geo import geodetic_to_ned

LMS = ((8.0, 1.0, -2.5), (-6.0, 6.0, -2.5), (1.0, -7.0, -2.5))


def expected_reports(msgs, origin=ORIGIN, tick_of=lambda s, tb: tb):
    """Independent reading: ``{(sysid, tick): {(kind, id): claim (3,)}}`` for every complete report of a tick
    (all chunks of a kind), in arrival order: the claim = the reporter's latest GLOBAL_POSITION_INT, moved to the
    report's time_boot_ms with its velocity, + the offset."""
    pos = {}
    chunks = defaultdict(dict)
    out = defaultdict(dict)
    for _, msg in msgs:
        s = msg.get_srcSystem()
        if msg.get_msgId() == GPI:
            n, e, d = geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, *origin)
            pos[s] = (np.array([n, e, d]), np.array([msg.vx, msg.vy, msg.vz]) * 0.01, msg.time_boot_ms)
        elif msg.get_msgId() == PEER:
            key = (s, msg.entity_kind, msg.time_boot_ms)
            ch = chunks[key]
            ch.setdefault(msg.chunk, msg)
            if len(ch) != msg.n_chunks or s not in pos:
                continue
            p, v, tb0 = pos[s]
            tb = msg.time_boot_ms
            if abs(tb - tb0) > 500:
                continue
            own = p + v * (tb - tb0) * 1e-3
            for k in range(msg.n_chunks):
                c = ch[k]
                for j in range(c.count):
                    out[(s, tick_of(s, tb))][(msg.entity_kind, c.ids[j])] = own + np.array([c.north_m[j], c.east_m[j], c.down_m[j]])
    return out


def check_cycles(cycles, ref, tick_of_cycle):
    """Every cycle holds exactly one tick: its masked rows' claims are that tick's reports, nothing else."""
    ticks = []
    for cy in cycles:
        tick = tick_of_cycle(cy)
        ticks.append(tick)
        want = {s for (s, t) in ref if t == tick}
        got = {s for s, ok in zip(cy.sysids, cy.mask) if ok}
        assert got == want, (cy.tick, tick, got, want)
        ei = cy.entity_index()
        for r, s in enumerate(cy.sysids):
            claims = ref.get((s, tick), {})
            have = {e for e in cy.entities if np.isfinite(cy.reports[r, ei[e]]).all()}
            assert have == {e for e in claims if e in ei}, (cy.tick, s)
            for e in have:
                np.testing.assert_allclose(cy.reports[r, ei[e]], claims[e], atol=1e-6, rtol=0)
    return ticks


def test_one_cycle_per_tick_shared_clock_with_losses_and_a_silent_reporter():
    cfg = SitlConfig(n_vehicles=5, landmarks_ned_m=LMS, peer_report_rate_hz=10.0)

    def drop(t, i, msg):
        if msg.get_msgId() != PEER:
            return False
        k = round(t * 10)
        return (i == 4  # vehicle 5 never sends peer reports
                or (i == 2 and k == 5 and msg.entity_kind == m.SWARM_ENTITY_VEHICLE)  # one kind of one report lost
                or (i == 1 and k == 9 and msg.entity_kind == m.SWARM_ENTITY_LANDMARK)
                or (i == 3 and k in (12, 13)))  # two whole reports lost

    msgs, _, _ = sitl_traffic(cfg, 30, drop=drop)
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3, 4, 5)))
    cycles = run(gw, msgs)
    ref = expected_reports(msgs)
    report_ticks = sorted({t for (_, t) in ref})
    # K report ticks in -> exactly K fused cycles out, in order, each holding exactly its tick's reports
    assert [cy.time_boot_ms for cy in cycles] == report_ticks and len(cycles) == 30
    check_cycles(cycles, ref, lambda cy: cy.time_boot_ms)
    # vehicle 5 never reports: it is waited for once (a newcomer), then holds nothing back
    assert all(5 not in cy.sysids for cy in cycles[1:])
    # complete ticks are fused at the arrival of their last report (latency 0 on the gateway clock)
    full = [cy for cy in cycles[1:] if cy.mask.all() and cy.time_boot_ms not in (500, 900, 1200, 1300)]
    assert len(full) >= 20
    for cy in full:
        lat = report_latencies(cy)
        assert lat.min() >= 0 and np.isclose(np.max(cy.report_t), cy.t) and lat.max() < 0.05 + cy.compute_s
    assert gw.counters["reports_late"] == 0


def test_one_cycle_per_tick_with_independent_boot_clocks_and_phases():
    """Real companions: every vehicle's time_boot_ms has its own zero and its reports their own phase."""
    n = 5
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=LMS, peer_report_rate_hz=10.0)
    msgs, _, _ = sitl_traffic(cfg, 40)
    boot = {1: 0, 2: 123_456, 3: 7_777, 4: 9_999_999, 5: 31}  # ms added to each vehicle's clock
    delay = {1: 0.0, 2: 0.013, 3: 0.031, 4: 0.047, 5: 0.062}  # s: each vehicle reports at its own phase
    moved = []
    for t, msg in msgs:
        s = msg.get_srcSystem()
        if hasattr(msg, "time_boot_ms"):
            msg.time_boot_ms += boot[s]
        moved.append((t + delay[s], msg))
    moved.sort(key=lambda x: x[0])
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    cycles = run(gw, moved)
    ref = expected_reports(moved, tick_of=lambda s, tb: tb - boot[s])
    assert not any(v.clock_group for v in gw.vehicles.values())  # no two clocks were taken for one
    ticks = check_cycles(cycles, ref, lambda cy: cy.time_boot_ms - boot[min(s for s, ok in zip(cy.sysids, cy.mask) if ok)])
    assert ticks == sorted({t for (_, t) in ref}) and len(cycles) == 40
    assert sum(cy.mask.all() for cy in cycles) >= 38


def test_shared_clock_reports_are_grouped_by_time_boot_ms_at_any_speedup():
    """The SITL at speedup 2 (its clock runs twice as fast as the gateway's): still one cycle per tick."""
    cfg = SitlConfig(n_vehicles=4, landmarks_ned_m=LMS, peer_report_rate_hz=10.0)
    msgs, _, _ = sitl_traffic(cfg, 30)
    fast = [(t / 2.0, msg) for t, msg in msgs]
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3, 4)))
    cycles = run(gw, fast)
    ref = expected_reports(fast)
    assert [cy.time_boot_ms for cy in cycles] == sorted({t for (_, t) in ref})
    check_cycles(cycles, ref, lambda cy: cy.time_boot_ms)
    assert {v.clock_group for v in gw.vehicles.values()} == {1}
