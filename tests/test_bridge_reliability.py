"""The probes of issue 10 that the gateway owns, socket-free on the SITL's real MAVLink bytes (the same with
real sockets: test_bridge_reliability_live.py). Each test names what it sends and what must hold; the figures
of docs/reliability.md come from bench/reliability.py, which runs the same probes.
"""

import math

import numpy as np
import pytest

from bridge.gateway import Gateway, GatewayConfig
from bridge_harness import GPI, ORIGIN, PEER, encoder, honest_rows, m, run, sitl_traffic, truth_at, wire
from sim.attacks import AttackConfig, BiasAttack, CollusionAttack, ReplacementAttack
from sim.sitl import SitlConfig

LMS = ((8.0, 1.0, -2.5), (-6.0, 6.0, -2.5), (1.0, -7.0, -2.5), (-4.0, -4.0, -2.5))


def _named(cy):
    return {s for s, f in zip(cy.sysids, cy.suspects) if f}


# ---- membership -----------------------------------------------------------------------------


def _invented(msgs, sysids, *, heartbeats=True, shift_m=30.0, start_t=0.0):
    """Four invented vehicles that behave like vehicles: a quadrotor HEARTBEAT from compid 1 every second, a
    GLOBAL_POSITION_INT near the swarm, and SWARM_PEER_REPORTs on the swarm's own clock claiming the three honest
    vehicles and the landmarks ``shift_m`` north of where they are (each reporter also claims itself)."""
    out = []
    clock = {}
    for t, msg in msgs:
        if msg.get_msgId() == GPI:
            clock[msg.get_srcSystem()] = (msg.time_boot_ms, msg.lat, msg.lon, msg.alt)
        if msg.get_msgId() != PEER or msg.get_srcSystem() != 1 or t < start_t:
            continue
        tb, lat, lon, alt = clock[1]
        for k, s in enumerate(sysids):
            enc = encoder(s)
            if heartbeats and msg.entity_kind == m.SWARM_ENTITY_VEHICLE and tb % 1000 == 0:
                out.append((t, wire(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 4, 3), s, enc=enc)))
            if msg.entity_kind == m.SWARM_ENTITY_VEHICLE:
                out.append((t, wire(m.MAVLink_global_position_int_message(tb, lat + 900 * (k + 1), lon, alt, 0, 0, 0, 0, 0), s, enc=enc)))
            n = [x + shift_m for x in msg.north_m]
            out.append((t, wire(m.MAVLink_swarm_peer_report_message(msg.time_boot_ms, msg.entity_kind, msg.chunk, msg.n_chunks, msg.count,
                                                                     msg.ids, n, msg.east_m, msg.down_m), s, enc=enc)))
    return sorted(msgs + out, key=lambda x: x[0])


@pytest.mark.parametrize("mode", ["roster", "behaviour"])
def test_four_invented_sysids_against_three_honest_vehicles(mode):
    """Sends: four invented sysids (10-13) that behave like vehicles and lie about everyone, among three honest
    SITL vehicles. Holds: nothing they send is fused (the consensus is bit-identical to the clean run), no honest
    vehicle is ever named, and the inventions are never admitted (roster; or, by behaviour, because no admitted
    vehicle sees them where they say they are)."""
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=LMS)
    msgs, truth, _ = sitl_traffic(cfg, 60)
    kw = {"sysids": (1, 2, 3)} if mode == "roster" else {"admit_after_s": 1.0}
    clean_gw = Gateway(GatewayConfig(origin=ORIGIN, **kw))
    clean = run(clean_gw, msgs)
    gw = Gateway(GatewayConfig(origin=ORIGIN, **kw))
    attacked = run(gw, _invented(msgs, (10, 11, 12, 13)))
    assert len(clean) > 30 and len(attacked) == len(clean)
    for a, b in zip(clean, attacked):
        assert a.sysids == b.sysids and a.entities == b.entities
        np.testing.assert_array_equal(a.fused, b.fused)
        assert not _named(b) and b.trusted
    assert gw.members() == (1, 2, 3)
    if mode == "roster":
        assert gw.counters["messages_not_in_roster"] > 0 and all(s not in gw.vehicles for s in (10, 11, 12, 13))
    else:
        assert {gw.vehicles[s].state for s in (10, 11, 12, 13)} == {"candidate"} and not gw.vehicles[10].witnesses


def test_a_liar_admitted_first_does_not_keep_the_honest_vehicles_out():
    """Sends: 4 SITL vehicles without a roster, vehicle 2 a liar (bias N(500, 1000) per coordinate), and the
    honest vehicles' first 6 s dropped, so the liar is admitted alone and its claims of them are all off. Holds:
    the honest vehicles are not kept out; each one the liar mentions joins, counted as disputed, after
    ``admit_after_s`` of mentions; then the majority names the liar. An invented sysid nobody admitted mentions
    stays a candidate (test above)."""
    cfg = SitlConfig(n_vehicles=4, landmarks_ned_m=LMS, byzantine=(2,))  # the default attack: bias N(500, 1000)
    msgs, _, _ = sitl_traffic(cfg, 160, drop=lambda t, i, msg: i != 1 and t < 6.0)  # i: the vehicle's index (sysid - 1)
    gw = Gateway(GatewayConfig(origin=ORIGIN, admit_after_s=1.0))
    cycles = run(gw, msgs)
    assert gw.members() == (1, 2, 3, 4), {s: v.state for s, v in gw.vehicles.items()}
    assert gw.counters["vehicles_admitted_disputed"] == 3  # nobody admitted saw them where they said they were
    assert all(gw.vehicles[s].admitted_t >= 6.0 + 1.0 for s in (1, 3, 4)) and gw.vehicles[2].admitted_t < 6.0
    late = [c for c in cycles if len(c.sysids) == 4][-20:]
    assert len(late) == 20 and all(_named(c) == {2} for c in late)


def test_invented_sysids_without_witnesses_are_capped_or_outvoted():
    """Sends: the same inventions with the witness rule off. Holds: with ``max_vehicles`` = 3 they are refused
    (counted); with room for them they are admitted, but their majority contradicts the honest vehicles' own
    telemetry: "no trustworthy majority", and no honest vehicle is named."""
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=LMS)
    msgs, _, _ = sitl_traffic(cfg, 60)
    forged = _invented(msgs, (10, 11, 12, 13))
    gw = Gateway(GatewayConfig(origin=ORIGIN, admit_after_s=1.0, admit_witnesses=0, max_vehicles=3))
    cycles = run(gw, forged)
    assert gw.members() == (1, 2, 3) and gw.counters["vehicles_over_cap"] == 4
    assert all(cy.trusted and not _named(cy) for cy in cycles)
    gw = Gateway(GatewayConfig(origin=ORIGIN, admit_after_s=1.0, admit_witnesses=0))
    cycles = run(gw, forged)
    late = [cy for cy in cycles if len(cy.sysids) == 7]
    assert late and all(not cy.trusted and "no trustworthy majority" in cy.verdict for cy in late)
    assert all(not (_named(cy) & {1, 2, 3}) for cy in cycles)


def test_silent_vehicles_and_landmarks_leave_and_injected_landmark_ids_never_stay():
    """Sends: vehicle 2 injects landmark ids 40-49 in every report for 3 s, then vehicle 3 goes silent. Holds: the
    injected ids are never fused (no quorum) and leave the layout ``entity_timeout_s`` after they stop; vehicle 3
    leaves the layout ``member_timeout_s`` after it was last heard; with the mission's landmark list the ids are
    never even tracked."""
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=LMS)
    msgs, _, _ = sitl_traffic(cfg, 120, drop=lambda t, i, msg: i == 2 and t > 6.0)
    out = []
    for t, msg in msgs:
        if msg.get_msgId() == PEER and msg.get_srcSystem() == 2 and msg.entity_kind == m.SWARM_ENTITY_LANDMARK and t < 3.0:
            k = msg.count  # its own report of the landmarks, plus ten invented ids
            ids = list(msg.ids[:k]) + list(range(40, 50)) + [0] * (6 - k)
            pad = lambda a, v: list(a[:k]) + [v] * 10 + [0.0] * (6 - k)  # noqa: E731
            msg = wire(m.MAVLink_swarm_peer_report_message(msg.time_boot_ms, 1, 0, 1, k + 10, ids, pad(msg.north_m, 1.0),
                                                           pad(msg.east_m, 2.0), pad(msg.down_m, 0.0)), 2)
        out.append((t, msg))
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3), entity_timeout_s=2.0, member_timeout_s=2.0))
    cycles = run(gw, out)
    assert all(all(e[1] < len(LMS) for e in cy.entities if e[0] == 1) for cy in cycles)
    assert not set(range(40, 50)) & set(gw._lms) and gw.counters["landmarks_removed"] >= 10
    assert gw.members() == (1, 2) and gw.vehicles[3].state == "left" and cycles[-1].sysids == (1, 2)
    gw2 = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3), landmark_ids=tuple(range(len(LMS)))))
    run(gw2, out)
    assert gw2.counters["claims_unknown_entity"] >= 10 * 25 and set(gw2._lms) == set(range(len(LMS)))


# ---- bounds -----------------------------------------------------------------------------------


def _edit_reports(msgs, sysid, fn):
    for _, msg in msgs:
        if msg.get_msgId() == PEER and msg.get_srcSystem() == sysid:
            fn(msg)
    return msgs


@pytest.mark.parametrize("value", [1e30, 3.0e38, math.inf, math.nan, 5000.0])
def test_absurd_and_non_finite_offsets_are_dropped_and_counted(value):
    """Sends: vehicle 2's every offset replaced by ``value`` (1e30, float32's max, inf, NaN, 5 km). Holds: those
    claims never reach a fusion (counted as too far / NaN), every fused value is finite and within the bounds,
    the honest vehicles' estimates stay on the truth, vehicle 2 is named unless its claims are not numbers (NaN /
    inf: unknown, not a lie) and no honest vehicle is ever named."""
    cfg = SitlConfig(n_vehicles=5, landmarks_ned_m=LMS)
    msgs, truth, _ = sitl_traffic(cfg, 40)

    def corrupt(msg):
        msg.north_m = [value] * 16

    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, 6))))
    cycles = run(gw, _edit_reports(msgs, 2, corrupt))
    c = gw.counters
    bound = gw.cfg.max_own_distance_m + gw.cfg.max_claim_distance_m
    for cy in cycles:
        has = np.isfinite(cy.reference).all(-1)
        assert np.isfinite(cy.fused[:, has]).all() and np.abs(cy.fused[:, has]).max() <= bound
        assert not _named(cy) & {1, 3, 4, 5}
        assert np.isnan(cy.reports[cy.sysids.index(2)]).all()
    tr = truth_at(truth, cycles[-1].time_boot_ms)
    assert np.linalg.norm(cycles[-1].fused[honest_rows(cycles[-1], (2,))] - tr[None], axis=-1).max() < 0.05
    if not math.isfinite(value):  # NaN / inf: not a number, counted with the NaNs (claims_nan)
        assert c["claims_nan"] == 40 * (5 + len(LMS)) and c["claims_too_far"] == 0
    else:
        assert c["claims_too_far"] == 40 * (5 + len(LMS)) and c["claims_nan"] == 0
        assert _named(cycles[-1]) == {2}


def test_absurd_own_positions_are_dropped():
    """Sends: vehicle 4's GLOBAL_POSITION_INT 1000 km north of the swarm from t = 1 s (then also its
    LOCAL_POSITION_NED 1000 km off). Holds: those positions are dropped and counted; it keeps its sane position from
    LOCAL_POSITION_NED + home while that is sane; once both are absurd its reports (claims need its own position)
    no longer reach the fusion; nobody is named."""
    cfg = SitlConfig(n_vehicles=4, landmarks_ned_m=LMS)
    msgs, truth, _ = sitl_traffic(cfg, 40)
    for t, msg in msgs:
        if msg.get_srcSystem() == 4 and t > 1.0:
            if msg.get_msgId() == GPI:
                msg.lat += 90_000_000
            elif msg.get_msgId() == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED and t > 2.5:
                msg.x += 1e6
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3, 4)))
    mid = run(gw, [(t, x) for t, x in msgs if t <= 2.5])
    assert gw.counters["positions_absurd"] >= 25 and gw.counters["reports_no_own_position"] == 0
    np.testing.assert_allclose(gw.vehicles[4].pos_ned_m, truth_at(truth, mid[-1].time_boot_ms)[3], atol=0.05)
    late = run(gw, [(t, x) for t, x in msgs if t > 2.5])
    assert gw.counters["reports_no_own_position"] >= 10
    assert all(4 not in cy.sysids or not cy.mask[cy.sysids.index(4)] for cy in late if cy.t > 2.5 + gw.cfg.max_report_age_s)
    assert all(not _named(cy) and cy.trusted for cy in mid + late)


# ---- reassembly --------------------------------------------------------------------------------


def test_junk_chunks_with_an_honest_sysid_never_disturb_its_reports():
    """Sends: between the two chunks of vehicle 4's every vehicle report (20 vehicles: 2 chunks each), junk chunks
    with sysid 4: ``n_chunks`` = 255, a chunk index past ``n_chunks``, a non-final chunk with count 7, the same
    time_boot_ms with another ``n_chunks``, a duplicate chunk 0 with other offsets, and chunks of ticks far from its
    clock and near it. Holds: every fused cycle is bit-identical to the clean run, vehicle 4 is never named, and
    every junk chunk is counted under its reason."""
    n = 20
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=LMS)
    msgs, _, _ = sitl_traffic(cfg, 30)
    clean_gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    clean = run(clean_gw, msgs)
    z = [0.0] * 16
    junk_msgs = []
    for t, msg in msgs:
        junk_msgs.append((t, msg))
        if msg.get_msgId() == PEER and msg.get_srcSystem() == 4 and msg.entity_kind == 0 and msg.chunk == 0:
            tb = msg.time_boot_ms
            for j in (m.MAVLink_swarm_peer_report_message(tb, 0, 0, 255, 16, [1] * 16, z, z, z),
                      m.MAVLink_swarm_peer_report_message(tb, 0, 3, 2, 4, [1] * 16, z, z, z),
                      m.MAVLink_swarm_peer_report_message(tb + 7, 0, 0, 2, 7, [1] * 16, z, z, z),
                      m.MAVLink_swarm_peer_report_message(tb, 0, 2, 3, 4, [1] * 16, [99.0] * 16, z, z),
                      m.MAVLink_swarm_peer_report_message(tb, 0, 0, 2, 16, list(range(1, 17)), [55.0] * 16, z, z),
                      m.MAVLink_swarm_peer_report_message(tb + 3_600_000, 0, 0, 2, 16, [1] * 16, z, z, z),
                      *[m.MAVLink_swarm_peer_report_message(tb + 20 + k, 0, 0, 2, 16, [1] * 16, [77.0] * 16, z, z) for k in range(6)]):
                junk_msgs.append((t, wire(j, 4)))
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    attacked = run(gw, junk_msgs)
    assert len(attacked) == len(clean) == 30
    for a, b in zip(clean, attacked):
        np.testing.assert_array_equal(a.reports, b.reports)
        np.testing.assert_array_equal(a.fused, b.fused)
        assert not _named(b) and b.trusted
    c = gw.counters
    assert c["chunks_bad"] == 2 * 30 + 30  # n_chunks 255, chunk >= n_chunks, count 7 in a non-final chunk
    assert c["chunks_mismatch"] == 30 and c["chunks_duplicate"] == 30 and c["chunks_bad_time"] == 30
    assert c["chunks_no_slot"] + c["reports_incomplete"] >= 30 and c["messages_bad"] == 0


# ---- origin ------------------------------------------------------------------------------------


def test_forged_position_before_the_swarm_is_heard_does_not_set_the_origin():
    """Sends: a GLOBAL_POSITION_INT 40 km away from sysid 1 (and one from an unknown sysid 99) before anything else,
    then the SITL swarm (its HOME_POSITIONs arrive later than its positions). Holds: the origin is the first valid
    home of an admitted vehicle, never the forged position; it stays put when the home moves later (PX4 moves it
    at arming)."""
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=LMS)
    msgs, _, sw = sitl_traffic(cfg, 40)
    forged = [(0.0, wire(m.MAVLink_global_position_int_message(0, 477_000_000, 85_000_000, 400_000, 0, 0, 0, 0, 0), s)) for s in (1, 99)]
    gw = Gateway(GatewayConfig(sysids=(1, 2, 3)))
    cycles = run(gw, forged + msgs)
    assert gw.origin_source in ("HOME_POSITION of sysid 1", "GLOBAL_POSITION_INT of sysid 1 after GPS fix")
    spawn1 = sw.spawn[0].numpy()
    np.testing.assert_allclose(gw.vehicles[1].pos_ned_m - gw.vehicles[2].pos_ned_m, spawn1 - sw.spawn[1].numpy(), atol=0.05)
    assert np.linalg.norm(gw.vehicles[1].pos_ned_m) < 0.05 and cycles and all(cy.trusted for cy in cycles)
    origin = gw.origin
    moved = wire(m.MAVLink_home_position_message(473_990_000, 85_470_000, 500_000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0), 2)
    gw.handle(moved, 2.1)
    assert gw.origin == origin and gw.vehicles[2].home_geo[0] == pytest.approx(47.399)


def test_ardupilot_pre_fix_zeros_and_nan_q_home():
    """Sends (pymavlink, ArduPilot-style): GLOBAL_POSITION_INT all zeros and GPS_RAW_INT fix_type 1 before the GPS
    fix, then fix_type 3, real positions and a HOME_POSITION whose ``q`` is four NaNs. Holds: the zeros are never a
    position nor the origin; the NaN ``q`` does not drop the home: the origin is that home."""
    gw = Gateway(GatewayConfig(sysids=(1,)))
    ap = m.MAV_AUTOPILOT_ARDUPILOTMEGA
    t = 0.0
    seq = [wire(m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, ap, 0, 0, 3, 3), 1)]
    for k in range(10):
        seq.append(wire(m.MAVLink_gps_raw_int_message(k * 100_000, 1, 0, 0, 0, 65535, 65535, 0, 65535, 0), 1))
        seq.append(wire(m.MAVLink_global_position_int_message(k * 100, 0, 0, 0, 0, 0, 0, 0, 65535), 1))
    home = (-353_632_610, 1_491_652_300, 584_000)
    seq.append(wire(m.MAVLink_gps_raw_int_message(1_000_000, 3, home[0], home[1], home[2], 100, 100, 0, 65535, 10), 1))
    nan = float("nan")
    seq.append(wire(m.MAVLink_home_position_message(home[0], home[1], home[2], 0.0, 0.0, 0.0, [nan] * 4, nan, nan, nan, 0), 1))
    seq.append(wire(m.MAVLink_global_position_int_message(1000, home[0] + 9, home[1], home[2] + 100, 100, 0, 0, 0, 0), 1))
    for msg in seq:
        t += 0.1
        gw.handle(msg, t)
    assert gw.counters["positions_no_fix"] == 10 and gw.counters["homes"] == 1
    assert gw.origin == pytest.approx((-35.363261, 149.16523, 584.0)) and gw.origin_source == "HOME_POSITION of sysid 1"
    gw.handle(wire(m.MAVLink_global_position_int_message(1100, home[0] + 90, home[1], home[2], 100, 0, 0, 0, 0), 1), t + 0.1)
    assert gw.vehicles[1].pos_ned_m == pytest.approx([1.0, 0.0, 0.0], abs=0.01)


# ---- the majority verdict ---------------------------------------------------------------------

ATTACKS = {
    "bias": BiasAttack(500.0, 1000.0),  # the paper's: mostly beyond the claim bound
    "colluding": CollusionAttack(magnitude=3.0),  # 30 m, within the bound: the liars agree among themselves
    "replacement": ReplacementAttack(distribution="normal", mu=500.0, sigma=1000.0),
}


def verdict_run(n: int, liars: tuple[int, ...], attack, ticks: int = 30, seed: int = 0):
    """(cycles, counters) of the gateway on an N-vehicle SITL swarm with ``liars`` under ``attack``."""
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=LMS, byzantine=liars, attack=AttackConfig(attack, malicious=tuple(s - 1 for s in liars)),
                     seed=seed)
    msgs, truth, _ = sitl_traffic(cfg, ticks)
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    return run(gw, msgs), gw


@pytest.mark.parametrize("attack", sorted(ATTACKS))
@pytest.mark.parametrize("n_liars", [1, 2, 3])
def test_majority_verdict_on_20_40_60_percent_liars(attack, n_liars):
    """Sends: 5 SITL vehicles, 1 / 2 / 3 of them (20 / 40 / 60 %) lying under the paper's bias, a 30 m collusion or
    the paper's replacement. Holds: with a liar minority every cycle has a trustworthy majority and only liars are
    ever named (false suspects: 0); with a colluding (or any) liar majority, the cycles say "no trustworthy
    majority" and no honest vehicle is ever named."""
    liars = tuple(range(2, 2 + n_liars))
    cycles, gw = verdict_run(5, liars, ATTACKS[attack])
    honest = {1, 2, 3, 4, 5} - set(liars)
    assert len(cycles) == 30
    assert all(not (_named(cy) & honest) for cy in cycles)  # false suspects: 0
    settled = cycles[3:]
    if n_liars < 3:
        assert all(cy.trusted for cy in cycles)
        assert _named(cycles[-1]) == set(liars)
    else:
        assert all(not cy.trusted and "no trustworthy majority" in cy.verdict for cy in settled)
        assert gw.summary()["verdict"]["trustworthy_majority"] is False
