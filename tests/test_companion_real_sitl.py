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
