"""Identity: a sysid is bound to the link and source it was first heard on; a second source is a
conflict (counted, kept, never delivered) and the real vehicle keeps flowing; roster; rebinding."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from bridge.gateway import Edge, Gateway, GatewayConfig
from bridge.identity import IdentityRegistry, describe_source
from bridge.links import dialect, open_link
from bridge.tlog import TlogWriter, read_tlog

m = dialect()


def _pkt(msg, sysid: int, compid: int = 1) -> bytes:
    return bytes(msg.pack(m.MAVLink(None, srcSystem=sysid, srcComponent=compid)))


def _hb():
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)


def _gpi(lat: int):
    return m.MAVLink_global_position_int_message(1000, lat, 85455940, 500000, 2500, 0, 0, 0, 0)


A, B = ("udpin://x", ("127.0.0.1", 1000)), ("udpin://x", ("127.0.0.1", 2000))


def test_registry_binds_learns_components_and_flags_conflicts():
    r = IdentityRegistry()
    assert r.admit(2, 1, A, 0.0) is None and r.admit(2, 191, A, 0.1) is None  # autopilot + companion on its link
    assert r.identities()[2] == (A, (1, 191))
    for k in range(5):
        assert r.admit(2, 1, B, 0.2 + k) == "identity_conflict"
    assert r.admit(2, 1, A, 5.0) is None  # the bound vehicle is not penalised
    (ev,) = r.conflicts()
    assert (ev.kind, ev.sysid, ev.packets, ev.first_s, ev.last_s) == ("conflict", 2, 5, 0.2, 4.2)
    assert ev.bound == describe_source(A) == "udpin://x from 127.0.0.1:1000" and ev.claimant.endswith("127.0.0.1:2000")
    assert r.counters["conflicts"] == 1 and r.counters["conflict_packets"] == 5
    assert r.summary()["events"][0]["claimant"] == ev.claimant


def test_only_a_heartbeat_binds_a_sysid():
    """A forged position sent before a vehicle is first heard must not take its identity: non-HEARTBEAT packets
    of an unbound sysid are refused (``unbound``); the real vehicle's HEARTBEAT binds it; rebinding a silent
    vehicle's sysid needs a HEARTBEAT from the new source too."""
    gpi, hb = _gpi(0).get_msgId(), _hb().get_msgId()
    r = IdentityRegistry(rebind_after_s=5.0)
    assert r.admit(1, 1, B, 0.0, gpi) == "unbound" and r.counters["unbound"] == 1 and 1 not in r.bindings
    assert r.admit(1, 1, A, 0.5, hb) is None and r.identities()[1][0] == A
    assert r.admit(1, 1, A, 0.6, gpi) is None  # bound: any message from its own source
    assert r.admit(1, 1, B, 1.0, hb) == "identity_conflict"  # a forged HEARTBEAT while the vehicle talks
    assert r.admit(1, 1, B, 9.0, gpi) == "unbound"  # silent past rebind_after_s: a position alone does not rebind
    assert r.identities()[1][0] == A
    assert r.admit(1, 1, B, 9.1, hb) is None and r.identities()[1][0] == B and r.counters["rebinds"] == 1


def test_roster_and_rebinding_after_silence_and_release():
    r = IdentityRegistry(roster=(1, 2), rebind_after_s=10.0)
    assert r.admit(9, 1, A, 0.0) == "not_in_roster" and r.counters["not_in_roster"] == 1
    assert r.admit(1, 1, A, 0.0) is None
    assert r.admit(1, 1, B, 9.0) == "identity_conflict"  # 9 s of silence: still bound
    assert r.admit(1, 1, B, 20.0) is None  # > 10 s silent: B takes over, a rebind event
    assert r.events[-1].kind == "rebind" and r.counters["rebinds"] == 1 and r.identities()[1][0] == B
    assert r.admit(1, 1, A, 20.5) == "identity_conflict"
    r.release(B)  # e.g. its TCP connection closed
    assert r.admit(1, 1, A, 21.0) is None
    with pytest.raises(ValueError, match="rebind_after_s"):
        IdentityRegistry(rebind_after_s=0)
    with pytest.raises(ValueError, match="roster"):
        IdentityRegistry(roster=(0,))


def test_memory_is_bounded_against_floods():
    r = IdentityRegistry(max_events=16, max_conflicts=32)
    r.admit(5, 1, A, 0.0)
    for port in range(5000):
        r.admit(5, 1, ("udpin://x", ("127.0.0.1", 10000 + port)), 1.0)
    for sysid in range(1, 256):
        r.admit(sysid, 1, A, 1.0)
    assert len(r.events) == 16 and len(r._conflicts) == 32 and len(r.bindings) == 255


async def _wait(cond, timeout_s: float = 5.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < t_end:
        await asyncio.sleep(0.01)


def test_rogue_sender_with_a_bound_sysid_is_a_conflict_and_the_vehicle_keeps_flowing(tmp_path):
    async def main():
        got = []
        rec = TlogWriter(tmp_path / "x.tlog")
        link = await open_link("udpin://127.0.0.1:0", lambda msg, t, lk: got.append(msg), recorder=rec)
        addr = ("127.0.0.1", link.local_port)
        real, rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            real.sendto(_pkt(_hb(), 2), addr)
            await _wait(lambda: len(got) >= 1)
            for k in range(10):
                rogue.sendto(_pkt(_gpi(999), 2), addr)  # spoofed sysid 2 from another address
                real.sendto(_pkt(_gpi(473977420 + k), 2), addr)
            await _wait(lambda: link.counters["rx_packets"] >= 21)
            c = link.counters
            assert c["drop_identity_conflict"] == 10 and c["rx_ok"] == 11
            assert [g.lat for g in got if g.get_type() == "GLOBAL_POSITION_INT"] == [473977420 + k for k in range(10)]
            (ev,) = link.identity.conflicts()
            assert ev.packets == 10 and ev.bound.endswith(f":{real.getsockname()[1]}") and ev.claimant.endswith(f":{rogue.getsockname()[1]}")
            real_addr = ("127.0.0.1", real.getsockname()[1])
            assert link.identities[2][0] == (link.name, real_addr)
            assert link.routes[2] == real_addr  # replies go to the real vehicle, never the rogue
        finally:
            real.close()
            rogue.close()
            link.close()
            rec.close()

    asyncio.run(asyncio.wait_for(main(), 20))
    recs = read_tlog(tmp_path / "x.tlog")
    assert len(recs) == 11 and all(p[5] == 2 for _, p in recs)  # only what was admitted is recorded
    assert 999 not in [m.MAVLink(None).decode(bytearray(p)).to_dict().get("lat") for _, p in recs]


def test_edge_shares_one_registry_across_links_and_enforces_the_roster():
    async def main():
        gw = Gateway(GatewayConfig(sysids=(1, 2)))
        edge = Edge(["udpin://127.0.0.1:0", "udpin://127.0.0.1:0"], gw)
        await edge.start()
        l0, l1 = edge.links
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            tx.sendto(_pkt(_hb(), 1), ("127.0.0.1", l0.local_port))
            await _wait(lambda: l0.counters["rx_ok"] >= 1)
            tx.sendto(_pkt(_hb(), 1), ("127.0.0.1", l1.local_port))  # same socket, other link: another source
            tx.sendto(_pkt(_hb(), 9), ("127.0.0.1", l1.local_port))  # not on the roster
            tx.sendto(_pkt(_hb(), 2), ("127.0.0.1", l1.local_port))
            await _wait(lambda: l1.counters["rx_packets"] >= 3)
            assert edge.identity is l0.identity is l1.identity
            assert l1.counters["drop_identity_conflict"] == 1 and l1.counters["drop_unknown_sysid"] == 1 and l1.counters["rx_ok"] == 1
            assert set(l0.identities) == {1} and set(l1.identities) == {2} and (l0.link_id, l1.link_id) == (0, 1)
            c = edge.counters()
            assert c["identity_conflicts"] == 1 and c["gateway_messages"] == 2
        finally:
            tx.close()
            edge.close()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_tcp_reconnect_rebinds_at_once():
    async def main():
        got = []
        link = await open_link("tcpin://127.0.0.1:0", lambda msg, t, lk: got.append(msg))
        try:
            for k in range(2):
                r, w = await asyncio.open_connection("127.0.0.1", link.local_port)
                w.write(_pkt(_hb(), 3))
                await w.drain()
                await _wait(lambda: len(got) >= k + 1)
                w.close()
                await _wait(lambda: len(link._writers) == 0)
            assert len(got) == 2 and link.counters["drop_identity_conflict"] == 0
            assert link.identity.counters["rebinds"] == 1
        finally:
            link.close()

    asyncio.run(asyncio.wait_for(main(), 20))
