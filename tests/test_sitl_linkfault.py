"""Link faults of the SITL: the seeded fault channel, its parsing and validation, and the faults on real
loopback sockets (loss, duplication, reordering, latency, outages, per vehicle and per direction)."""

from __future__ import annotations

import os
import socket
import time

import pytest

from sim.sitl import dialect
from sim.sitl.config import SitlConfig
from sim.sitl.linkfault import FaultChannel, LinkFault, parse_link_fault
from sim.sitl.net import SitlThread, free_port_block

sg = dialect.load()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---- the channel --------------------------------------------------------------------------------


def test_loss_rate_and_reproducibility():
    f = LinkFault(loss_pct=30.0, seed=5)
    a, b, c = FaultChannel(f, 1, "tx"), FaultChannel(f, 1, "tx"), FaultChannel(LinkFault(loss_pct=30.0, seed=6), 1, "tx")
    da = [len(a.delays(0.0)) for _ in range(10_000)]
    db = [len(b.delays(0.0)) for _ in range(10_000)]
    dc = [len(c.delays(0.0)) for _ in range(10_000)]
    assert da == db and da != dc  # same seed, same decisions; another seed, others
    lost = da.count(0) / len(da)
    assert 0.28 < lost < 0.32 and a.counters["fault_dropped"] == da.count(0)
    other_vehicle = FaultChannel(f, 2, "tx")
    assert [len(other_vehicle.delays(0.0)) for _ in range(200)] != da[:200]


def test_latency_jitter_duplicates_reordering_outages():
    ch = FaultChannel(LinkFault(latency_ms=100.0, jitter_ms=20.0, duplicate_pct=25.0, dup_gap_ms=5.0, reorder_pct=10.0, reorder_ms=40.0,
                                outages=((2.0, 1.0),), seed=1), 3, "rx")
    outs = [ch.delays(0.5) for _ in range(4000)]
    firsts = [d[0] for d in outs]
    assert min(firsts) >= 0.1 and max(firsts) < 0.1 + 0.02 + 0.04 + 1e-9
    dups = [d for d in outs if len(d) == 2]
    assert 0.22 < len(dups) / len(outs) < 0.28 and all(d[1] - d[0] >= 0.005 - 1e-12 for d in dups)
    held = [d for d in firsts if d >= 0.14]
    assert 0.08 < len(held) / len(outs) < 0.12 and ch.counters["fault_reordered"] == len(held)
    assert all(ch.delays(t) == [] for t in (2.0, 2.5, 2.999)) and ch.delays(3.0) != []
    assert ch.counters["fault_outage_dropped"] == 3
    # plan groups packets by departure time and keeps their order within a group
    flat = FaultChannel(LinkFault(latency_ms=10.0), 1, "tx")
    assert flat.plan([b"a", b"b", b"c"], 0.0) == [(0.01, [b"a", b"b", b"c"])]


def test_parse_and_validate():
    f = parse_link_fault("loss=30,latency=80,jitter=20,dup=2,reorder=5,outage=20+10,outage=60+5,vehicles=2;4-5,dir=tx,seed=7")
    assert (f.loss_pct, f.latency_ms, f.jitter_ms, f.duplicate_pct, f.reorder_pct) == (30.0, 80.0, 20.0, 2.0, 5.0)
    assert f.outages == ((20.0, 10.0), (60.0, 5.0)) and f.vehicles == (2, 4, 5) and f.direction == "tx" and f.seed == 7
    for bad, why in (("loss=130", "loss_pct"), ("loss=x", "could not convert"), ("outage=5", "outage"), ("speed=3", "unknown field"),
                     ("dir=up", "direction"), ("latency", "key=value"), ("vehicles=4-2", "range"), ("jitter=nan", "jitter_ms")):
        with pytest.raises(ValueError, match=why):
            parse_link_fault(bad)
    with pytest.raises(ValueError, match="two specs"):
        SitlConfig(n_vehicles=3, link_faults=(LinkFault(loss_pct=1.0), LinkFault(latency_ms=5.0, vehicles=(2,))))
    with pytest.raises(ValueError, match="not a vehicle"):
        SitlConfig(n_vehicles=3, link_faults=(LinkFault(loss_pct=1.0, vehicles=(4,)),))
    # one spec per direction is fine
    SitlConfig(n_vehicles=2, link_faults=(LinkFault(loss_pct=1.0, direction="tx"), LinkFault(latency_ms=5.0, direction="rx")))


def test_cli_rejects_bad_link_fault_realism_and_param_options():
    from typer.testing import CliRunner

    from bridge.cli import app

    for args, want in ((["--link-fault", "loss=lots"], "--link-fault"), (["--param", "RTL_ALT"], "--param"),
                       (["--param", "RTL_ALT=10"], "not a px4 parameter"), (["--realism", "wat"], "unknown preset")):
        r = CliRunner().invoke(app, ["sitl", *args])
        assert r.exit_code == 2 and want in r.output, (args, r.output)


# ---- on the wire ------------------------------------------------------------------------------------


class _Rx:
    """A raw UDP receiver on an OS-assigned port that parses everything that arrives (with arrival times)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.parser = sg.MAVLink(None)
        self.parser.robust_parsing = True
        self.got: list[tuple[float, object]] = []

    def pump(self, seconds: float, stop=None) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            now = time.monotonic()
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    self.got.append((now, msg))
            if stop is not None and stop():
                return

    def close(self) -> None:
        self.sock.close()


def _sitl(rx: _Rx, n: int = 1, **kw) -> SitlThread:
    cfg = SitlConfig(n_vehicles=n, udp_remote_base=rx.port, udp_remote_stride=0, udp_local_base=0, peer_report_rate_hz=0, **kw)
    return SitlThread(cfg)


def test_tx_loss_on_udp_drops_the_counted_share():
    rx = _Rx()
    try:
        with _sitl(rx, n=2, link_faults=(LinkFault(loss_pct=30.0, vehicles=(2,), direction="tx", seed=3),)) as sitl:
            rx.pump(3.0)
            # both in one call on the SITL's loop: two calls would let a tick drop one more packet between them
            c, tx = sitl.call(lambda s: (s.all_counters(), s.links[1].faults.tx.counters["fault_dropped"]))
    finally:
        rx.close()
    by = {1: 0, 2: 0}
    for _, msg in rx.got:
        by[msg.get_srcSystem()] += 1
    assert c["fault_dropped"] == tx > 0
    offered = by[2] + tx
    assert 0.2 < tx / offered < 0.4  # ~30 % of vehicle 2's packets
    assert by[1] > 0.9 * offered  # vehicle 1 is not affected


def test_duplicates_and_reordering_show_in_the_sequence_numbers():
    rx = _Rx()
    try:
        with _sitl(rx, link_faults=(LinkFault(duplicate_pct=100.0, reorder_pct=20.0, reorder_ms=60.0, seed=1),)):
            rx.pump(2.5)
    finally:
        rx.close()
    seqs = [msg.get_seq() for _, msg in rx.got]
    counts: dict[int, int] = {}
    for s in seqs:
        counts[s] = counts.get(s, 0) + 1
    assert sum(1 for v in counts.values() if v >= 2) > 0.9 * len(counts)  # every packet twice (seq wraps at 256)
    firsts = list(dict.fromkeys(seqs))
    backwards = sum(1 for a, b in zip(firsts, firsts[1:]) if (b - a) % 256 > 128)
    assert backwards > 0  # some packets overtaken


@pytest.mark.parametrize("direction", ["tx", "rx"])
def test_latency_delays_the_answer(direction):
    rx = _Rx()
    try:
        with _sitl(rx, link_faults=(LinkFault(latency_ms=300.0, direction=direction),)) as sitl:
            rx.pump(3.0, stop=lambda: any(m_.get_type() == "HEARTBEAT" for _, m_ in rx.got))
            cmd = sg.MAVLink_command_long_message(1, 1, 520, 0, 0, 0, 0, 0, 0, 0, 0).pack(sg.MAVLink(None, 255, 190))
            rx.sock.sendto(cmd, ("127.0.0.1", sitl.ports[0]))
            t_sent = time.monotonic()
            rx.pump(10.0, stop=lambda: any(m_.get_type() == "COMMAND_ACK" for _, m_ in rx.got))
    finally:
        rx.close()
    t_ack = next(t for t, m_ in rx.got if m_.get_type() == "COMMAND_ACK")
    assert t_ack - t_sent >= 0.27  # at least the latency (a loaded machine only adds to it)


def test_outage_window_sends_nothing_then_recovers():
    rx = _Rx()
    try:
        with _sitl(rx, link_faults=(LinkFault(outages=((1.0, 1.0),)),)) as sitl:
            rx.pump(4.0)
            c = sitl.call(lambda s: s.all_counters())
    finally:
        rx.close()
    stamps = [m_.time_boot_ms for _, m_ in rx.got if m_.get_type() == "GLOBAL_POSITION_INT"]
    assert any(t < 950 for t in stamps) and any(t > 2100 for t in stamps)
    assert not [t for t in stamps if 1050 <= t < 1950]  # nothing from inside the outage
    assert c["fault_outage_dropped"] > 30


def test_rx_loss_on_tcp_commands_go_unanswered():
    base = free_port_block(1, kind="tcp", stride=10)
    cfg = SitlConfig(n_vehicles=1, autopilot="ardupilot", tcp_base=base, peer_report_rate_hz=0,
                     link_faults=(LinkFault(loss_pct=100.0, direction="rx"),))
    from pymavlink import mavutil

    with SitlThread(cfg) as sitl:
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{base}", source_system=255, source_component=190, dialect="swarmguard")
        try:
            assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None  # telemetry flows (tx unaffected)
            for _ in range(5):
                conn.mav.command_long_send(1, 1, 520, 0, 0, 0, 0, 0, 0, 0, 0)
            assert conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
            c = sitl.call(lambda s: s.all_counters())
        finally:
            conn.close()
    assert c["fault_dropped"] >= 5 and c["vehicle_commands"] == 0
