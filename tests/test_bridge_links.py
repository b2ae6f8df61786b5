"""Links: URL parsing, the robust decoder's drop counters, real loopback sockets, .tlog round trip."""

import asyncio
import math
import socket

import pytest
from pymavlink import mavutil

from bridge.links import Decoder, LinkError, dialect, open_link, parse_url
from bridge.tlog import TlogError, TlogWriter, read_tlog

m = dialect()


def _enc(sysid: int):
    return m.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _pkt(msg, sysid: int = 1) -> bytes:
    return bytes(msg.pack(_enc(sysid)))


def _hb():
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def _lpn(x: float):
    return m.MAVLink_local_position_ned_message(10, x, 0.0, -1.0, 0.0, 0.0, 0.0)


def _peer(north0: float):
    n = [north0] + [0.0] * 15
    return m.MAVLink_swarm_peer_report_message(5, m.SWARM_ENTITY_LANDMARK, 0, 1, 1, [0] * 16, n, [0.0] * 16, [0.0] * 16)


@pytest.mark.parametrize("url,kind,port", [("udpin://127.0.0.1:14540", "udpin", 14540), ("udp://:14550", "udpin", 14550),
                                           ("udpout://127.0.0.1:14580", "udpout", 14580), ("tcp://127.0.0.1:5760", "tcp", 5760),
                                           ("tcpin://0.0.0.0:0", "tcpin", 0)])
def test_parse_url(url, kind, port):
    ep = parse_url(url)
    assert (ep.kind, ep.port) == (kind, port)


def test_parse_url_errors_name_the_problem():
    assert parse_url("runs/x.tlog").kind == "tlog"
    for bad, word in [("serial:///dev/ttyUSB0", "scheme"), ("udpin://127.0.0.1", "PORT"), ("udpin://127.0.0.1:99999", "port"),
                      ("tcp://127.0.0.1:0", "non-zero"), ("nonsense", "expected"), ("", "non-empty")]:
        with pytest.raises(LinkError, match=word):
            parse_url(bad)


def test_decoder_counts_every_drop_reason():
    dec = Decoder(allowed_sysids={1, 2})
    good = _pkt(_hb(), 1)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown_msg = bytearray(_pkt(_hb(), 1))
    unknown_msg[7:10] = (60000).to_bytes(3, "little")  # msgid nobody defines (CRC fails before? no: unknown ids skip CRC)
    out = []
    out += dec.feed(good, datagram=True)
    out += dec.feed(bytes(bad_crc), datagram=True)
    out += dec.feed(b"\x01\x02garbage\x03", datagram=True)
    out += dec.feed(good[:7], datagram=True)  # truncated datagram
    out += dec.feed(bytes(unknown_msg), datagram=True)
    out += dec.feed(_pkt(_hb(), 9), datagram=True)  # sysid not allowed
    out += dec.feed(_pkt(_hb(), 255), datagram=True)  # our own echo
    out += dec.feed(_pkt(_lpn(math.nan), 2), datagram=True)
    out += dec.feed(_pkt(_peer(math.inf), 2), datagram=True)  # inf inside an array field
    out += dec.feed(_pkt(_lpn(1.0), 2) + _pkt(_peer(3.0), 1), datagram=True)  # two good ones in one datagram
    c = dec.counters
    # NaN/inf float fields are not a reason to drop a message any more (autopilots send NaN for
    # "unknown"); the gateway checks the fields it uses
    assert [msg.get_type() for msg in out] == ["HEARTBEAT", "LOCAL_POSITION_NED", "SWARM_PEER_REPORT", "LOCAL_POSITION_NED",
                                               "SWARM_PEER_REPORT"]
    assert math.isnan(out[1].x) and math.isinf(out[2].north_m[0])
    assert c["drop_bad_crc"] == 1 and c["drop_malformed"] >= 1 and c["drop_truncated"] == 1
    assert c["drop_unknown_msg"] == 1 and c["drop_unknown_sysid"] == 1 and c["drop_own_echo"] == 1
    assert c["rx_ok"] == 5


def test_decoder_stream_resyncs_after_garbage():
    dec = Decoder()
    stream = b"\xfd\x05\x00junk" + _pkt(_hb(), 3) + b"\x00\x11" + _pkt(_lpn(2.0), 3)
    got = []
    for k in range(0, len(stream), 7):  # arbitrary TCP segmentation
        got += dec.feed(stream[k:k + 7], datagram=False)
    assert [g.get_type() for g in got][-1] == "LOCAL_POSITION_NED"
    assert dec.counters["drop_malformed"] + dec.counters["drop_bad_crc"] >= 1


def test_udp_links_over_loopback_exchange_real_bytes():
    async def main():
        got = []
        srv = await open_link("udpin://127.0.0.1:0", lambda msg, t, link: got.append((msg, t)))
        cli = await open_link(f"udpout://127.0.0.1:{srv.local_port}", lambda msg, t, link: got.append((msg, t)))
        try:
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            raw.sendto(_pkt(_hb(), 7), ("127.0.0.1", srv.local_port))
            raw.sendto(b"\xfe\x09garbage", ("127.0.0.1", srv.local_port))
            for _ in range(200):
                if srv.routes.get(7):
                    break
                await asyncio.sleep(0.01)
            assert srv.send(_lpn(4.0), 7)  # routed back to sysid 7's address
            raw.settimeout(2.0)
            data, _ = raw.recvfrom(2048)
            back = Decoder(own_sysid=254).feed(data, datagram=True)
            assert back[0].get_type() == "LOCAL_POSITION_NED" and back[0].x == 4.0 and back[0].get_srcSystem() == 255
            assert not srv.send(_lpn(4.0), 42) and srv.counters["tx_no_route"] == 1
            raw.close()
            assert srv.counters["rx_ok"] == 1 and srv.counters["drop_truncated"] + srv.counters["drop_malformed"] >= 1
        finally:
            srv.close()
            cli.close()
        assert got and all(isinstance(t, int) and t > 1_600_000_000_000_000 for _, t in got)

    asyncio.run(asyncio.wait_for(main(), 10))


def test_tcp_links_over_loopback():
    async def main():
        got = []
        srv = await open_link("tcpin://127.0.0.1:0", lambda msg, t, link: got.append(msg))
        cli = await open_link(f"tcp://127.0.0.1:{srv.local_port}")
        try:
            w = cli._writers and next(iter(cli._writers))
            w.write(_pkt(_hb(), 4) + b"\x00\x00" + _pkt(_lpn(5.0), 4))
            for _ in range(200):
                if len(got) >= 2:
                    break
                await asyncio.sleep(0.01)
            assert [g.get_type() for g in got] == ["HEARTBEAT", "LOCAL_POSITION_NED"]
        finally:
            srv.close()
            cli.close()

    asyncio.run(asyncio.wait_for(main(), 10))


def test_open_link_errors_are_link_errors():
    async def main():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
            with pytest.raises(LinkError, match="cannot open"):
                await open_link(f"udpin://127.0.0.1:{port}")
        with pytest.raises(LinkError, match="cannot open"):
            await open_link("tcp://127.0.0.1:1", timeout_s=2.0)

    asyncio.run(asyncio.wait_for(main(), 10))


def test_tlog_round_trip_byte_for_byte(tmp_path):
    p = tmp_path / "x.tlog"
    pkts = [_pkt(_hb(), 1), _pkt(_lpn(1.5), 2), _pkt(_peer(2.0), 3)]
    # a signed v2 packet (13 extra bytes) and a MAVLink 1 packet must frame correctly too
    signer = _enc(4)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    pkts.append(bytes(_hb().pack(signer)))
    pkts.append(bytes(_hb().pack(_enc(5), force_mavlink1=True)))
    recs = [(1_700_000_000_000_000 + 1000 * k, pk) for k, pk in enumerate(pkts)]
    with TlogWriter(p) as w:
        for t, pk in recs:
            w.write(t, pk)
    assert read_tlog(p) == recs
    assert p.read_bytes() == b"".join(t.to_bytes(8, "big") + pk for t, pk in recs)
    # pymavlink's own tlog reader reads what we wrote
    conn = mavutil.mavlink_connection(str(p), dialect="swarmguard")
    types = []
    while True:
        msg = conn.recv_match(blocking=False)
        if msg is None:
            break
        types.append(msg.get_type())
    assert types[:3] == ["HEARTBEAT", "LOCAL_POSITION_NED", "SWARM_PEER_REPORT"]
    # a cut file is an error naming the offset (strict), or stops cleanly (lenient)
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(p.read_bytes()[:-5])
    with pytest.raises(TlogError, match="byte"):
        read_tlog(cut)
    assert read_tlog(cut, strict=False) == recs[:-1]
    with pytest.raises(TlogError, match="cannot read"):
        read_tlog(tmp_path / "missing.tlog")


def test_tlog_link_bits_trailing_garbage_and_cuts(tmp_path):
    from bridge.tlog import iter_tlog, record_link

    p = tmp_path / "links.tlog"
    t0 = 1_700_000_000_000_000
    with TlogWriter(p) as w:
        w.write(t0 + 5, _pkt(_hb(), 1), link=2)  # MAVProxy's link number in the low 2 bits
        w.write(t0 + 1000, _pkt(_lpn(1.0), 2), link=1)
        w.write(t0 + 2001, _pkt(_lpn(2.0), 3))  # no link given: the timestamp as is
    recs = read_tlog(p, with_link=True)
    assert [(t, k) for t, _, k in recs] == [(t0 + 6, 2), (t0 + 1001, 1), (t0 + 2001, 1)]
    assert record_link(recs[0][0]) == 2
    conn = mavutil.mavlink_connection(str(p), dialect="swarmguard")  # pymavlink reads the same link numbers
    links = []
    while (msg := conn.recv_match(blocking=False)) is not None:
        links.append(conn._link)
    assert links == [2, 1, 1]
    # trailing garbage: strict names the byte, lenient keeps every whole record before it
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(p.read_bytes() + b"\x00" * 8 + b"garbage!")
    with pytest.raises(TlogError, match=f"byte {len(p.read_bytes()) + 8}"):
        read_tlog(junk)
    assert read_tlog(junk, strict=False) == read_tlog(p)
    # cut inside the 8-byte timestamp and inside the header
    data = p.read_bytes()
    for cut in (len(data) - len(_pkt(_lpn(2.0), 3)) - 3, len(data) - len(_pkt(_lpn(2.0), 3)) + 2):
        c = tmp_path / f"cut{cut}.tlog"
        c.write_bytes(data[:cut])
        with pytest.raises(TlogError):
            read_tlog(c)
        assert len(list(iter_tlog(c, strict=False))) == 2


def test_links_record_what_was_admitted_and_sent_and_replay_binds_the_same(tmp_path):
    """A udpin link's tlog holds the admitted packets (link number 0) and what it sent; played back
    through a tlog link the same messages arrive with the same timestamps."""
    p = tmp_path / "rec.tlog"

    async def record():
        got = []
        with TlogWriter(p) as rec:
            link = await open_link("udpin://127.0.0.1:0", lambda msg, t, lk: got.append((t, msg.get_type())), recorder=rec)
            s1, s2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s1.sendto(_pkt(_hb(), 4), ("127.0.0.1", link.local_port))
                for _ in range(200):
                    if got:
                        break
                    await asyncio.sleep(0.01)
                s2.sendto(_pkt(_lpn(9.0), 4), ("127.0.0.1", link.local_port))  # sysid 4 from another socket: refused
                s1.sendto(_pkt(_lpn(1.0), 4), ("127.0.0.1", link.local_port))
                for _ in range(200):
                    if len(got) >= 2 and link.counters["drop_identity_conflict"]:
                        break
                    await asyncio.sleep(0.01)
                assert link.send(_lpn(3.0), 4)
            finally:
                s1.close()
                s2.close()
                link.close()
        return got

    async def play():
        got = []
        link = await open_link(str(p), lambda msg, t, lk: got.append((t, msg.get_type())), tlog_speed=0)
        for _ in range(500):
            if link.finished:
                break
            await asyncio.sleep(0.01)
        assert link.counters["drop_own_echo"] == 1 and set(link.identities) == {4}
        assert link.identities[4][0] == (str(p), 0)
        return got

    live = asyncio.run(asyncio.wait_for(record(), 10))
    recs = read_tlog(p, with_link=True)
    assert len(recs) == 3 and [r[2] for r in recs] == [0, 0, 0] and recs[-1][1][5] == 255
    assert asyncio.run(asyncio.wait_for(play(), 10)) == live
