"""The bridge (gateway + ``fly``) on the SITL's faulty and real-autopilot-like traffic (issue 14: "30 % loss -> the
mission still completes; an outage -> fly holds, then recovers"; the bridge on ``--realism`` traffic).

Everything runs in lock-step on simulated time (:class:`bridge.evaluate.LockStepLoop`: real MAVLink bytes both
ways, no sockets, no wall clock), so the outcomes do not depend on the machine's load. The faults are the SITL's own
(``SitlConfig.link_faults``, applied by the same seeded :class:`sim.sitl.linkfault.FaultChannel` the SITL's network
edge uses) and the quirks its ``--realism`` presets (``sim.sitl.realism``). Outcomes: the vehicles' true positions
against the landmarks, the gateway's suspects and origin, the controller's phases, counters and events, and the fault
counters.
"""

import math

import numpy as np
import pytest

from bridge.evaluate import LockStepLoop
from bridge.fly import FlightController, FlyConfig, ScriptedPolicy
from bridge.gateway import Gateway, GatewayConfig, StreamRequester
from sim.attacks import AttackConfig, BiasAttack
from sim.sitl import LinkFault, SitlConfig, Swarm
from sim.sitl.realism import realism_preset

HOME = SitlConfig()
ORIGIN = (HOME.home_lat_deg, HOME.home_lon_deg, HOME.home_alt_m)
LMS = ((6.0, 2.0, -2.5), (-5.0, 4.0, -2.5), (0.0, -6.0, -2.5), (4.0, -4.0, -2.5))


def _loop(n, lms, *, origin=ORIGIN, fcfg=None, requester_last=False, **sitl_kw):
    gw = Gateway(GatewayConfig(origin=origin, sysids=tuple(range(1, n + 1))))
    fcfg = fcfg or FlyConfig(world_scale_m=10.0)
    ctl = FlightController(gw, ScriptedPolicy(fcfg), fcfg)
    sw = Swarm(SitlConfig(n_vehicles=n, landmarks_ned_m=lms, **sitl_kw))
    req = StreamRequester(sysids=gw.cfg.sysids)
    loop = LockStepLoop(sw, gw, [ctl, req] if requester_last else [req, ctl])  # [req, ctl]: as the fly command runs it
    return loop, gw, ctl, sw


def _coverage(p, lms, who=None) -> float:
    """mpe2's coverage over ``who`` (vehicle indices): the landmarks' summed nearest-vehicle horizontal distance (m)."""
    p = p if who is None else p[list(who)]
    lm = np.asarray(lms)
    return float(np.linalg.norm(p[:, None, :2] - lm[None, :, :2], axis=-1).min(0).sum())


def _named(gw) -> tuple[int, ...]:
    last = gw.last
    return tuple(s for s, f in zip(last.sysids, last.suspects) if f) if last is not None else ()


def test_no_fault_spec_is_a_pass_through():
    """Without link faults the loop builds no channel (and counts nothing): the fault hook changes nothing."""
    loop, _, _, _ = _loop(2, LMS[:2])
    loop.run_until(2.0, lambda: False)
    assert loop.faults == {} and set(loop.fault_counters().values()) == {0}
    assert loop.gw.last is not None and loop.gw.last.mask.all()  # every report arrived


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_thirty_percent_loss_both_ways_the_honest_still_reach_the_landmarks_and_the_liar_is_named(autopilot):
    """30 % of the packets lost in each direction on every link (seeded): all four vehicles take off and fly; the three
    honest ones (scripted greedy policy on the fused estimates) cover the three landmarks the liar's bias would pull them
    from; the gateway still names the liar (sysid 4)."""
    lms = LMS[:3]
    atk = AttackConfig(BiasAttack(6.0, 1.0), malicious=(3,))
    loop, gw, ctl, sw = _loop(4, lms, byzantine=(4,), attack=atk, autopilot=autopilot,
                              link_faults=(LinkFault(loss_pct=30.0, direction="both", seed=3),))
    p0 = sw.pos.numpy().copy()
    honest = (0, 1, 2)
    assert loop.run_until(90.0, lambda: len(ctl.flying()) == 4), ({s: ctl.phase(s) for s in ctl.vehicles}, list(ctl.events)[-5:])
    t_fly = loop.t
    done = loop.run_until(t_fly + 60.0, lambda: _coverage(sw.pos.numpy(), lms, honest) < 1.5 and 4 in _named(gw))
    p1 = sw.pos.numpy()
    fc = loop.fault_counters()
    assert fc["fault_dropped"] > 1000, fc  # the faults did act, on both directions
    assert loop.faults[(0, "rx")].counters["fault_dropped"] > 0 and loop.faults[(0, "tx")].counters["fault_dropped"] > 0
    assert done, (_coverage(p0, lms, honest), _coverage(p1, lms, honest), _named(gw), loop.t - t_fly)
    assert _named(gw) == (4,), _named(gw)
    assert [ctl.phase(s) for s in (1, 2, 3, 4)] == ["fly"] * 4, ctl.counters
    assert ctl.counters["vehicles_failed"] == 0, ctl.events


def test_loss_is_seeded_and_reproducible():
    """The same seed and the same traffic make the same decisions (the channel draws its uniforms per packet)."""
    runs = []
    for _ in range(2):
        loop, _, ctl, sw = _loop(2, LMS[:2], link_faults=(LinkFault(loss_pct=30.0, latency_ms=40, jitter_ms=30, seed=5),))
        loop.run_until(15.0, lambda: False)
        runs.append((loop.fault_counters(), dict(ctl.counters), sw.pos.numpy().copy()))
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    np.testing.assert_array_equal(runs[0][2], runs[1][2])
    assert runs[0][0]["fault_dropped"] > 0 and runs[0][0]["fault_delayed"] > 0


def _outage_run(autopilot, fcfg, length_s=5.0):
    """Fly 3 vehicles; 1 s after the swarm flies (the time measured on the same swarm without faults: the lock-step run is
    deterministic) every link goes silent both ways for ``length_s``. -> (loop, ctl, sw, outage start, coverage at it)."""
    lms = LMS[:3]
    probe, _, pctl, _ = _loop(3, lms, autopilot=autopilot, fcfg=fcfg)
    assert probe.run_until(90.0, lambda: len(pctl.flying()) == 3)
    start = math.ceil(probe.t) + 1.0
    loop, gw, ctl, sw = _loop(3, lms, autopilot=autopilot, fcfg=fcfg,
                              link_faults=(LinkFault(outages=((start, length_s),), direction="both", seed=1),))
    loop.run_until(start - 0.05, lambda: False)
    assert len(ctl.flying()) == 3 and ctl.counters["holds"] == 0, ({s: ctl.phase(s) for s in ctl.vehicles}, ctl.events)
    cov = _coverage(sw.pos.numpy(), lms)
    assert cov > 3.0, cov  # the mission is not done when the links go
    loop.run_until(start + length_s, lambda: False)  # the outage
    fc = loop.fault_counters()
    assert fc["fault_outage_dropped"] > 0 and fc["fault_dropped"] == 0, fc
    return loop, ctl, sw, start, cov


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_outage_on_all_links_holds_every_vehicle_then_it_resumes_and_finishes(autopilot):
    """A 5 s outage on every link, both ways, mid-mission, with ``stream_stop_s`` (8 s) longer than the outage: every
    vehicle is held (stale data) within a second, its setpoint stream keeps going (zero velocity), and when the links
    come back it is resumed after ``resume_s`` and the swarm finishes the mission (covers the landmarks)."""
    lms = LMS[:3]
    loop, ctl, sw, start, cov0 = _outage_run(autopilot, FlyConfig(world_scale_m=10.0, stream_stop_s=8.0))
    ev = [(e["sysid"], e["event"], e["t_s"]) for e in ctl.events]
    for s in (1, 2, 3):
        holds = [t for x, e, t in ev if x == s and e == "hold"]
        assert holds and start <= holds[0] < start + 1.0, ev
        assert ctl.phase(s) == "hold", ctl.phase(s)
    assert not any(e in ("resumed", "stream_stopped") for _, e, _ in ev), ev
    done = loop.run_until(start + 60.0, lambda: ctl.counters["resumed"] >= 3 and _coverage(sw.pos.numpy(), lms) < 1.5)
    ev = [(e["sysid"], e["event"], e["t_s"]) for e in ctl.events]
    assert done, (ctl.counters, ev[-10:], cov0, _coverage(sw.pos.numpy(), lms))
    for s in (1, 2, 3):
        assert any(x == s and e == "resumed" and t >= start + 5.0 for x, e, t in ev), ev
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["fly"] * 3, ctl.counters
    assert ctl.counters["streams_stopped"] == 0 and ctl.counters["vehicles_failed"] == 0, ev


def test_outage_longer_than_stream_stop_stops_the_streams_and_they_stay_stopped():
    """The same 5 s outage with the default ``stream_stop_s`` (2 s): hold, then the setpoint stream stops (the autopilot's
    own failsafe takes over), and -- as documented in ``bridge.fly`` -- a stopped stream stays stopped when the links come
    back: no setpoint goes to those vehicles again."""
    loop, ctl, sw, start, _ = _outage_run("px4", FlyConfig(world_scale_m=10.0))
    ev = [(e["sysid"], e["event"], e["t_s"]) for e in ctl.events]
    for s in (1, 2, 3):
        holds = [t for x, e, t in ev if x == s and e == "hold"]
        stops = [t for x, e, t in ev if x == s and e == "stream_stopped"]
        assert holds and start <= holds[0] < start + 1.0, ev
        assert stops and holds[0] + 1.9 <= stops[0] < start + 5.0, ev
    sent = ctl.counters["setpoints_sent"]
    loop.run_until(loop.t + 10.0, lambda: False)
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["stream_stopped"] * 3, ctl.counters
    assert ctl.counters["setpoints_sent"] == sent and ctl.counters["resumed"] == 0, ctl.counters
    assert ctl.counters["streams_stopped"] == 3, ctl.counters


def _realism_run(autopilot, requester_last=False):
    n, lms = 3, LMS[:3]
    real = realism_preset(autopilot, autopilot)
    loop, gw, ctl, sw = _loop(n, lms, origin=None, autopilot=autopilot, realism=real, requester_last=requester_last)
    zeros = {"seen": 0}
    orig_feed = loop.dec.feed

    def feed(data, datagram=False):  # count what the vehicles send: the zero positions before the fix
        out = orig_feed(data, datagram=datagram)
        for d in out:
            if d.get_type() == "GLOBAL_POSITION_INT" and d.lat == 0 and d.lon == 0:
                zeros["seen"] += 1
        return out

    loop.dec.feed = feed
    armed_before_fix = []

    def until():
        if loop.t < real.gps_fix_delay_s and any(ctl.phase(s) not in ("unknown", "wait", "set_guided") for s in (1, 2, 3)):
            armed_before_fix.append(loop.t)
        return len(ctl.flying()) == n

    assert loop.run_until(150.0, until), ({s: ctl.phase(s) for s in ctl.vehicles}, list(ctl.events)[-6:])
    t_fly = loop.t
    loop.run_until(t_fly + 30.0, lambda: _coverage(sw.pos.numpy(), lms) < 1.5)
    return real, loop, gw, ctl, sw, zeros["seen"], armed_before_fix, t_fly


@pytest.mark.parametrize("autopilot,requester_last", [
    ("ardupilot", False),  # as the fly command orders its controllers (an ACK of fly's own request once cancelled the position stream's)
    ("ardupilot", True),
    ("px4", False),
])
def test_realism_origin_is_the_valid_home_and_fly_waits_for_the_fix(autopilot, requester_last):
    """The flavour's measured quirks (ArduPilot: zero GLOBAL_POSITION_INT before the GPS fix, HOME_POSITION with a NaN
    quaternion, home ~10 s after the fix, arming refused ~33 s more, streams only on request; PX4: the fix after 1 s,
    arming refused 1.5 s more): the gateway takes its origin from a valid home, not from the zero positions; fly
    arms nobody before the fix and then flies the swarm to its landmarks."""
    real, loop, gw, ctl, sw, zeros, armed_before_fix, t_fly = _realism_run(autopilot, requester_last)
    assert gw.origin is not None and gw.origin_source is not None, gw.origin
    lat, lon, alt = gw.origin
    assert abs(lat - HOME.home_lat_deg) < 1e-3 and abs(lon - HOME.home_lon_deg) < 1e-3, gw.origin  # metres, not 0,0
    assert abs(alt - HOME.home_alt_m) < 5.0, gw.origin
    # the gateway's rule: the first valid home, or an own position after the GPS fix (ArduPilot's fix comes ~10 s
    # before its home), never the zeros
    assert gw.origin_source.startswith("HOME_POSITION") or gw.origin_source.endswith("after GPS fix"), gw.origin_source
    for s in (1, 2, 3):  # every home was taken (ArduPilot's NaN quaternion did not spoil it), metres from the origin
        hg = gw.vehicles[s].home_geo
        assert hg is not None and all(math.isfinite(x) for x in hg), hg
        assert abs(hg[0] - lat) < 2e-4 and abs(hg[1] - lon) < 2e-4, (hg, gw.origin)
    if autopilot == "ardupilot":
        assert zeros > 0 and gw.counters["positions_no_fix"] > 0  # the quirk was there, and dropped
    assert not armed_before_fix, armed_before_fix
    assert t_fly > real.gps_fix_delay_s + max(real.home_delay_s, real.arming_delay_s), t_fly  # armed once the autopilot lets it
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["fly"] * 3 and ctl.counters["vehicles_failed"] == 0, ctl.events
    assert _coverage(sw.pos.numpy(), LMS[:3]) < 1.5, sw.pos


@pytest.mark.slow
def test_thirty_percent_loss_over_real_sockets_the_swarm_still_reaches_its_landmarks():
    """The same 30 % loss both ways, this time applied by the SITL's own network edge (``sim.sitl.net``) on real loopback
    TCP to an :class:`bridge.gateway.Edge` with the controller: the swarm takes off and covers the landmarks. Outcomes
    only: the run stops as soon as they are reached, and the bound (600 s wall) only stops a run that never gets there."""
    import asyncio

    from bridge.gateway import Edge
    from sim.sitl import SitlThread

    lms = LMS[:3]

    async def main():
        gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3)))
        fcfg = FlyConfig(world_scale_m=10.0)
        ctl = FlightController(gw, ScriptedPolicy(fcfg), fcfg)
        scfg = SitlConfig(n_vehicles=3, autopilot="ardupilot", tcp_base=0, landmarks_ned_m=lms,
                          link_faults=(LinkFault(loss_pct=30.0, direction="both", seed=3),))
        with SitlThread(scfg) as sitl:
            edge = Edge([f"tcp://127.0.0.1:{p}" for p in sitl.ports], gw, controllers=[StreamRequester(sysids=(1, 2, 3)), ctl])
            await edge.start()
            p0 = sitl.call(lambda s: s.swarm.pos.numpy().copy())
            stop = asyncio.Event()

            async def watch():
                while not stop.is_set():
                    p = sitl.call(lambda s: s.swarm.pos.numpy().copy())
                    if len(ctl.flying()) == 3 and _coverage(p, lms) < 1.5:
                        stop.set()
                    await asyncio.sleep(0.5)

            w = asyncio.ensure_future(watch())
            await edge.run(stop, duration_s=600.0)
            stop.set()
            await w
            p1 = sitl.call(lambda s: s.swarm.pos.numpy().copy())
            counters = sitl.call(lambda s: s.all_counters())
        return ctl, p0, p1, counters

    ctl, p0, p1, counters = asyncio.run(main())
    assert counters["fault_dropped"] > 0, counters
    assert [ctl.phase(s) for s in (1, 2, 3)] == ["fly"] * 3, (ctl.counters, list(ctl.events)[-6:])
    assert _coverage(p1, lms) < 1.5, (_coverage(p0, lms), _coverage(p1, lms))
