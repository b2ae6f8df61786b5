"""What real autopilots do with a companion computer's traffic, and the companion + fly loop on them.

Skipped unless the environment names the real builds (``tests/real_sitl.py``). Bounded waits; loopback only.

- ``test_real_*_forwarding``: does the autopilot's MAVLink router pass a companion's packets (sysid = the vehicle's,
  compid 191) from one link to another? A known message (NAMED_VALUE_FLOAT) as the control, the swarmguard dialect's
  SWARM_PEER_REPORT (id 54000, unknown to the autopilot) as the question. The answer picks the companion topology
  (docs/bridge.md, "Companion computers").
"""

from __future__ import annotations

import socket
import time
from collections import Counter

from bridge.decode import dialect
from tests.real_sitl import AP_HOME, AP_KINDS, PX4_HOME, PX4_KINDS, UDP, ap_ports, free, instances, needs_ardupilot, needs_px4, \
    px4_ports, start_ardupilot, start_px4, stop

m = dialect()
COMPANION = 191


def _companion_packets(sysid: int, enc) -> list[bytes]:
    """One burst of a companion's packets on behalf of ``sysid``: HEARTBEAT, NAMED_VALUE_FLOAT, SWARM_PEER_REPORT."""
    msgs = [
        m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3),
        m.MAVLink_named_value_float_message(int(time.monotonic() * 1000) & 0xFFFFFFFF, b"probe", 1.0),
        m.MAVLink_swarm_peer_report_message(int(time.monotonic() * 1000) & 0xFFFFFFFF, m.SWARM_ENTITY_VEHICLE, 0, 1, 1,
                                            [sysid] + [0] * 15, [0.0] * 16, [0.0] * 16, [0.0] * 16),
    ]
    out = []
    for msg in msgs:
        out.append(bytes(msg.pack(enc)))
        enc.seq = (enc.seq + 1) % 256
    return out


def _count(parser, data: bytes, seen: Counter) -> None:
    for msg in parser.parse_buffer(data) or []:
        if msg.get_type() != "BAD_DATA":
            seen[(msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent())] += 1


def _parser():
    p = m.MAVLink(None)
    p.robust_parsing = True
    return p


def _tcp(port: int, deadline: float) -> socket.socket:
    while True:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            s.setblocking(False)
            return s
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _report(name: str, seen: Counter, sysid: int) -> tuple[int, int, int]:
    nvf = seen[("NAMED_VALUE_FLOAT", sysid, COMPANION)]
    spr = seen[("SWARM_PEER_REPORT", sysid, COMPANION)]
    hb = seen[("HEARTBEAT", sysid, COMPANION)]
    print(f"{name}: the other link got NAMED_VALUE_FLOAT x{nvf}, HEARTBEAT x{hb}, SWARM_PEER_REPORT x{spr} from ({sysid}, {COMPANION})")
    return nvf, hb, spr


@needs_ardupilot
def test_real_ardupilot_forwards_known_messages_but_not_message_54000(tmp_path):
    (i,) = instances(ap_ports, 1, AP_KINDS, first=30)
    proc = start_ardupilot(i, 1, tmp_path / "ap", AP_HOME)
    enc = m.MAVLink(None, srcSystem=1, srcComponent=COMPANION)
    gcs = m.MAVLink(None, srcSystem=255, srcComponent=190)
    seen: Counter = Counter()
    sent = 0
    try:
        deadline = time.monotonic() + 30.0
        a = _tcp(5760 + 10 * i, deadline)  # SERIAL0: the companion's side
        b = _tcp(5762 + 10 * i, deadline)  # SERIAL1: another link (a GCS)
        pb = _parser()
        t_end = time.monotonic() + 12.0
        next_hb = 0.0
        while time.monotonic() < t_end:
            if time.monotonic() >= next_hb:  # both clients say who they are (ArduPilot routes to channels it heard)
                next_hb = time.monotonic() + 1.0
                for s in (a, b):
                    s.sendall(bytes(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(gcs)))
                    gcs.seq = (gcs.seq + 1) % 256
            for pkt in _companion_packets(1, enc):
                a.sendall(pkt)
                sent += 1
            time.sleep(0.2)
            for s, count in ((a, False), (b, True)):
                while True:
                    try:
                        data = s.recv(65536)
                    except BlockingIOError:
                        break
                    if not data:
                        break
                    if count:
                        _count(pb, data, seen)
        a.close()
        b.close()
    finally:
        stop([proc])
    nvf, hb, spr = _report(f"ArduCopter (SERIAL0 -> SERIAL1, {sent} packets sent)", seen, 1)
    assert nvf > 0 and hb > 0  # ArduPilot's router passes a companion's known messages to its other links
    assert spr == 0  # ... but drops a message id it has no CRC extra for (54000): it never reaches the other link


@needs_px4
def test_real_px4_forwards_known_messages_but_not_message_54000(tmp_path):
    import pytest

    if not free(14550, UDP):
        pytest.skip("UDP 14550 (PX4's GCS link target) is in use")
    (i,) = instances(px4_ports, 1, PX4_KINDS, first=1, last=9)
    gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs_sock.bind(("127.0.0.1", 14550))
    gcs_sock.setblocking(False)
    comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    comp.bind(("127.0.0.1", 14540 + i))  # the offboard/onboard link's remote end: where a companion sits
    comp.setblocking(False)
    proc = start_px4(i, tmp_path / "px4", PX4_HOME)
    sysid = i + 1
    enc = m.MAVLink(None, srcSystem=sysid, srcComponent=COMPANION)
    gcs = m.MAVLink(None, srcSystem=255, srcComponent=190)
    seen: Counter = Counter()
    sent = 0
    px4_addr = None
    try:
        pg = _parser()
        t_end = time.monotonic() + 25.0
        next_hb = 0.0
        while time.monotonic() < t_end:
            if time.monotonic() >= next_hb:  # PX4 forwards only to links that have heard somebody: the GCS says hello
                next_hb = time.monotonic() + 1.0
                gcs_sock.sendto(bytes(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(gcs)),
                                ("127.0.0.1", 18570 + i))
                gcs.seq = (gcs.seq + 1) % 256
            while True:
                try:
                    data, addr = comp.recvfrom(65536)
                except BlockingIOError:
                    break
                px4_addr = addr
            while True:
                try:
                    data, _ = gcs_sock.recvfrom(65536)
                except BlockingIOError:
                    break
                _count(pg, data, seen)
            if px4_addr is not None:
                for pkt in _companion_packets(sysid, enc):
                    comp.sendto(pkt, px4_addr)
                    sent += 1
            if seen[("NAMED_VALUE_FLOAT", sysid, COMPANION)] >= 20:
                time.sleep(2.0)
                for _ in range(50):
                    try:
                        data, _ = gcs_sock.recvfrom(65536)
                    except BlockingIOError:
                        break
                    _count(pg, data, seen)
                break
            time.sleep(0.2)
    finally:
        stop([proc])
        gcs_sock.close()
        comp.close()
    assert px4_addr is not None, "PX4 never sent on its offboard link"
    nvf, hb, spr = _report(f"PX4 (offboard link -> GCS link, {sent} packets sent)", seen, sysid)
    assert nvf > 0  # PX4's mavlink forwarding (-f) passes a companion's known messages to the GCS link
    assert spr == 0  # ... but not message 54000, which its parser does not know


# ---- companion + fly on real autopilots ------------------------------------------------------------------------------
import asyncio  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tests.real_sitl import home_shifted  # noqa: E402

REAL_N = 3
REAL_ATTACK = {"model": "bias", "mu": 3.0, "sigma": 0.5}  # scenario units x 10 m: a ~30 m lie
REAL_LANDMARKS = ((12.0, -2.0, -2.5), (12.0, 10.0, -2.5), (-8.0, 4.0, -2.5))
"""NED metres from the origin (the first vehicle's home); the vehicles start 4 m apart eastwards."""
FLY_CYCLES = 200
"""Fused cycles (~20 s at 10 Hz) after every vehicle reached the fly phase: then the flight ends."""


def _wait_tcp(port: int, deadline: float) -> None:
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


def _real_loop(flavour: str, autopilot_urls: list[str], companion_urls: list[str], sysids: tuple[int, ...], origin, wall_limit_s: float) -> dict:
    """fly (scripted policy) + gateway on ``autopilot_urls`` and a companion link; the companion on ``companion_urls``."""
    from bridge.companion import Companion, CompanionConfig, CompanionEdge
    from bridge.fly import FlightController, FlyConfig, ScriptedPolicy
    from bridge.gateway import Edge, Gateway, GatewayConfig, StreamRequester

    liar = sysids[1]
    t_launch = time.monotonic()
    out: dict = {"flavour": flavour, "sysids": list(sysids), "liar": liar}

    async def main():
        gw = Gateway(GatewayConfig(defense="geomed_su", origin=origin, sysids=sysids, landmark_ids=tuple(range(len(REAL_LANDMARKS)))))
        fcfg = FlyConfig(telemetry_timeout_s=2.0, fusion_timeout_s=2.0)
        ctl = FlightController(gw, ScriptedPolicy(fcfg), fcfg)
        comp = Companion(CompanionConfig(landmarks_ned_m=REAL_LANDMARKS, origin=origin, byzantine=(liar,), attack=REAL_ATTACK, seed=1,
                                         sysids=sysids, max_age_s=1.0))
        done = asyncio.Event()
        st = {"fly_t": None, "fly_k": None, "start": {}, "armed_t": {}}
        box = {}

        def on_cycle(cy):
            edge = box["edge"]
            now = time.monotonic()
            for s in sysids:
                ph = ctl.phase(s)
                if ph in ("takeoff", "climb", "prestream", "offboard", "fly") and s not in st["armed_t"]:
                    st["armed_t"][s] = now - t_launch
                if ph == "fly" and s not in st["start"] and comp.tracks.get(s) is not None and comp.tracks[s].pos_ned_m is not None:
                    st["start"][s] = comp.tracks[s].pos_ned_m
            if st["fly_k"] is None and all(ctl.phase(s) == "fly" for s in sysids):
                st["fly_k"], st["fly_t"] = len(edge.cycles), now - t_launch
            if st["fly_k"] is not None and len(edge.cycles) - st["fly_k"] >= FLY_CYCLES:
                done.set()

        edge = box["edge"] = Edge(autopilot_urls + ["udpin://127.0.0.1:0?companion"], gw, controllers=[StreamRequester(sysids=sysids), ctl],
                                  on_cycle=on_cycle)
        edge.keep_cycles = True
        await edge.start()
        cedge = CompanionEdge(companion_urls, comp, to=[f"udpout://127.0.0.1:{edge.links[-1].local_port}"])
        await cedge.start()
        stop_c = asyncio.Event()
        crun = asyncio.ensure_future(cedge.run(stop_c))
        await asyncio.wait_for(edge.run(done, duration_s=wall_limit_s), wall_limit_s + 30)
        stop_c.set()
        await asyncio.wait_for(crun, 10)
        return edge, ctl, comp, cedge, st

    edge, ctl, comp, cedge, st = asyncio.run(main())
    cycles = edge.cycles
    k0 = st["fly_k"] if st["fly_k"] is not None else len(cycles)
    flying = cycles[k0:]
    named = {s: (sum(bool(c.suspects[c.sysids.index(s)]) for c in flying if s in c.sysids) / len(flying) if flying else None) for s in sysids}
    lm = np.asarray(REAL_LANDMARKS)
    approach = {}
    for s in sysids:
        a = ctl.policy.assigned.get(s) if hasattr(ctl.policy, "assigned") else None
        p0, p1 = st["start"].get(s), comp.tracks[s].pos_ned_m if s in comp.tracks else None
        if a is None or p0 is None or p1 is None:
            continue
        approach[s] = {"landmark": int(a), "start_m": round(float(np.linalg.norm(lm[a, :2] - np.asarray(p0[:2]))), 2),
                       "end_m": round(float(np.linalg.norm(lm[a, :2] - np.asarray(p1[:2]))), 2)}
    out.update({
        "wall_s": round(time.monotonic() - t_launch, 1), "armed_after_launch_s": {s: round(v, 1) for s, v in st["armed_t"].items()},
        "all_flying_after_launch_s": None if st["fly_t"] is None else round(st["fly_t"], 1), "cycles": len(cycles),
        "cycles_flying": len(flying), "suspect_fraction_flying": named, "distance_to_landmark": approach,
        "companion": {k: v for k, v in cedge.counters().items() if v},
        "identity": {k: v for k, v in edge.identity.counters.items() if v},
        "phases": {s: ctl.phase(s) for s in sysids}, "controller": {k: v for k, v in ctl.counters.items() if v},
    })
    print("COMPANION-REAL " + json.dumps(out, default=str))
    fig = os.environ.get("SWARMGUARD_FIGURES")
    if fig:
        with open(fig, "a", encoding="utf-8") as f:
            f.write(json.dumps(out, default=str) + "\n")
    return out


def _check_real(r: dict) -> None:
    assert r["all_flying_after_launch_s"] is not None and r["cycles_flying"] >= FLY_CYCLES, r
    assert r["identity"].get("companions_bound", 0) == REAL_N and r["identity"].get("conflicts", 0) == 0, r
    named = r["suspect_fraction_flying"]
    assert named[r["liar"]] > 0.8 and max(v for s, v in named.items() if s != r["liar"]) < 0.2, r
    for s, d in r["distance_to_landmark"].items():
        if s != r["liar"]:
            assert d["end_m"] < 0.5 * d["start_m"] or d["end_m"] < 1.0, (s, d, r)
    assert len([s for s in r["distance_to_landmark"] if s != r["liar"]]) == REAL_N - 1, r


@pytest.mark.slow
@needs_ardupilot
def test_real_ardupilot_companion_and_fly(tmp_path):
    """3 real ArduCopters: fly on SERIAL0 (5760+10i), the companion on SERIAL1 (5762+10i), reports to the gateway."""
    ins = instances(ap_ports, REAL_N, AP_KINDS, first=30)
    homes = [home_shifted(AP_HOME, 0.0, 4.0 * k) for k in range(REAL_N)]
    procs = [start_ardupilot(i, k + 1, tmp_path / f"ap{k}", homes[k], log=tmp_path / f"ap{k}.log") for k, i in enumerate(ins)]
    try:
        deadline = time.monotonic() + 30.0
        for i in ins:
            _wait_tcp(5760 + 10 * i, deadline)
            _wait_tcp(5762 + 10 * i, deadline)
        r = _real_loop("ardupilot", [f"tcp://127.0.0.1:{5760 + 10 * i}" for i in ins], [f"tcp://127.0.0.1:{5762 + 10 * i}" for i in ins],
                       tuple(range(1, REAL_N + 1)), homes[0], wall_limit_s=240.0)
    finally:
        stop(procs)
    _check_real(r)


@pytest.mark.slow
@needs_px4
def test_real_px4_companion_and_fly(tmp_path):
    """3 real PX4 (SIH): fly on the offboard links (udpin 14540+i), the companion on the GCS link (udpin 14550)."""
    if not free(14550, UDP):
        pytest.skip("UDP 14550 (PX4's GCS link target) is in use")
    ins = instances(px4_ports, REAL_N, PX4_KINDS, first=1, last=9)
    homes = [home_shifted(PX4_HOME, 0.0, 4.0 * k) for k in range(REAL_N)]
    procs = []
    try:
        procs = [start_px4(i, tmp_path / f"px4-{k}", homes[k], log=tmp_path / f"px4-{k}.log") for k, i in enumerate(ins)]
        r = _real_loop("px4", [f"udpin://127.0.0.1:{14540 + i}" for i in ins], ["udpin://127.0.0.1:14550"],
                       tuple(i + 1 for i in ins), homes[0], wall_limit_s=180.0)
    finally:
        stop(procs)
    _check_real(r)
