"""Fuzz of decoder + gateway (issue 10): random bytes, bit-flipped and truncated real frames, and well-formed
messages with random field values (NaN, inf, float32 extremes, any integer) from real and invented sysids,
interleaved with a real SITL swarm's traffic. Must hold: never an exception (nothing counted as a bad message
either), never a non-finite or out-of-bound fused value, counters consistent.
"""

import math
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.gateway import GATEWAY_COUNTERS, Gateway, GatewayConfig
from bridge.links import Decoder
from bridge_harness import ORIGIN, encoder, m
from sim.sitl import SitlConfig, Swarm

_BASE: list[tuple[float, bytes]] = []


def base_traffic() -> list[tuple[float, bytes]]:
    """3 SITL vehicles, 8 report ticks: ``(t, packet)``."""
    if not _BASE:
        cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=((5.0, 0.0, -2.5), (0.0, 5.0, -2.5)))
        sw = Swarm(cfg)
        encs = [encoder(i + 1) for i in range(3)]
        for k in range(16):
            t = k * 0.05 + 1e-9
            for i, msg in sw.tick(t):
                _BASE.append((t, bytes(msg.pack(encs[i]))))
                encs[i].seq = (encs[i].seq + 1) % 256
    return _BASE


f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
u8, u16, u32 = (st.integers(0, 2 ** b - 1) for b in (8, 16, 32))
i16, i32 = st.integers(-2 ** 15, 2 ** 15 - 1), st.integers(-2 ** 31, 2 ** 31 - 1)
near_tb = st.one_of(u32, st.integers(0, 1500))  # the SITL's clock runs 0..800 ms here
lat = st.one_of(i32, st.just(0), st.integers(473_970_000, 473_990_000))
lon = st.one_of(i32, st.just(0), st.integers(85_450_000, 85_460_000))

MESSAGES = st.one_of(
    st.builds(lambda *a: m.MAVLink_heartbeat_message(*a), st.integers(0, 43), st.integers(0, 20), u8, u32, u8, st.just(3)),
    st.builds(lambda *a: m.MAVLink_global_position_int_message(*a), near_tb, lat, lon, i32, i32, i16, i16, i16, u16),
    st.builds(lambda *a: m.MAVLink_local_position_ned_message(*a), near_tb, f32, f32, f32, f32, f32, f32),
    st.builds(lambda la, lo, al, x, y, z, q, t: m.MAVLink_home_position_message(la, lo, al, x, y, z, q, 0.0, 0.0, 0.0, t),
              lat, lon, i32, f32, f32, f32, st.lists(f32, min_size=4, max_size=4), st.integers(0, 2 ** 63)),
    st.builds(lambda tu, fx, la, lo, al: m.MAVLink_gps_raw_int_message(tu, fx, la, lo, al, 100, 100, 0, 0, 10),
              st.integers(0, 2 ** 63), u8, lat, lon, i32),
    st.builds(lambda tb, kind, chunk, n, count, ids, a, b, c: m.MAVLink_swarm_peer_report_message(tb, kind, chunk, n, count, ids, a, b, c),
              near_tb, st.integers(0, 3), st.integers(0, 4), st.integers(0, 4), st.integers(0, 20).map(lambda x: min(x, 255)),
              st.lists(st.one_of(st.integers(0, 5), u16), min_size=16, max_size=16),
              *[st.lists(st.one_of(f32, st.floats(-50, 50)), min_size=16, max_size=16)] * 3),
)


@st.composite
def events(draw):
    base = base_traffic()
    kind = draw(st.sampled_from(["raw", "flip", "trunc", "msg"]))
    where = draw(st.integers(0, len(base)))
    if kind == "raw":
        return where, draw(st.binary(min_size=0, max_size=300))
    if kind in ("flip", "trunc"):
        pkt = bytearray(base[draw(st.integers(0, len(base) - 1))][1])
        if kind == "trunc":
            return where, bytes(pkt[: draw(st.integers(0, len(pkt) - 1))])
        for bit in draw(st.lists(st.integers(0, 8 * len(pkt) - 1), min_size=1, max_size=4)):
            pkt[bit // 8] ^= 1 << (bit % 8)
        return where, bytes(pkt)
    msg = draw(MESSAGES)
    if msg.get_msgId() == m.MAVLINK_MSG_ID_SWARM_PEER_REPORT:
        msg.count = min(msg.count, 255)
    sysid = draw(st.sampled_from([1, 2, 3, 7, 200, 255]))
    compid = draw(st.sampled_from([1, 1, 191]))
    try:
        return where, bytes(msg.pack(encoder(sysid, compid)))
    except (struct.error, OverflowError, ValueError):
        return where, b""


def check(gw: Gateway, cycles: list, n_handled: int) -> None:
    c = gw.counters
    assert set(c) == set(GATEWAY_COUNTERS)
    assert c["messages"] == n_handled and c["messages_bad"] == 0
    assert c["reports_complete"] <= c["report_chunks"] and c["cycles"] == len(cycles)
    assert c["claims_nan"] + c["claims_too_far"] + c["claims_unknown_entity"] <= c["claims"]
    assert c["positions"] + c["positions_no_fix"] + c["positions_absurd"] <= c["messages"]
    assert c["cycles_untrusted"] + c["cycles_ambiguous"] <= c["cycles"] and c["cycles_by_timeout"] <= c["cycles"]
    bound = gw.cfg.max_own_distance_m + gw.cfg.max_claim_distance_m + 400.0
    for cy in cycles:
        has = np.isfinite(cy.reference).all(-1)
        assert not np.isinf(cy.reports).any() and not np.isinf(cy.reference).any()
        for arr in (cy.fused, cy.baseline):
            assert np.isfinite(arr[:, has]).all() and np.abs(arr[:, has]).max(initial=0.0) <= bound
        assert np.isfinite(cy.scores).all() and cy.suspects.dtype == bool
    json_ok = gw.summary()
    assert json_ok["counters"] == c


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(events(), min_size=1, max_size=40), st.booleans())
def test_fuzzed_frames_never_break_the_gateway(evs, roster):
    base = base_traffic()
    stream = list(base)
    for where, data in sorted(evs, key=lambda e: e[0], reverse=True):
        t = stream[min(where, len(stream) - 1)][0]
        stream.insert(where, (t, data))
    dec = Decoder(own_sysid=255)
    gw = Gateway(GatewayConfig(origin=None if roster else ORIGIN, sysids=(1, 2, 3) if roster else None, admit_after_s=0.0))
    cycles, n = [], 0
    for t, data in stream:
        for msg in dec.feed(data, datagram=True):
            n += 1
            cycles.extend(gw.handle(msg, t))
    cycles.extend(gw.poll(stream[-1][0] + 1.0))
    check(gw, cycles, n)
    dc = dec.counters
    assert dc["rx_ok"] == n and dc["rx_ok"] + sum(v for k, v in dc.items() if k.startswith("drop_")) >= len([d for _, d in stream if d]) - 1


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 97), min_size=1, max_size=60), st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(0, 7)), max_size=30))
def test_fuzzed_byte_stream_segmentation_and_bit_flips(cuts, flips):
    """A TCP-like byte stream (no datagram boundaries) of the real traffic with bits flipped, cut at random."""
    base = base_traffic()
    data = bytearray(b"".join(p for _, p in base))
    ends = np.cumsum([len(p) for _, p in base])  # byte offset -> the time its packet was sent
    for pos, bit in flips:
        data[pos % len(data)] ^= 1 << bit
    dec = Decoder(own_sysid=255)
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=(1, 2, 3)))
    cycles, n, off, k = [], 0, 0, 0
    while off < len(data):
        step = cuts[k % len(cuts)]
        k += 1
        t = base[min(int(np.searchsorted(ends, off + step - 1, side="right")), len(base) - 1)][0]
        for msg in dec.feed(bytes(data[off:off + step]), datagram=False):
            n += 1
            cycles.extend(gw.handle(msg, t))
        off += step
    check(gw, cycles, n)
    if not flips:
        assert dec.counters["drop_bad_crc"] == 0 and len(cycles) >= 6


def test_packed_field_extremes_reach_the_gateway_as_numbers():
    """The float32 extremes the fuzz draws really arrive (the decoder passes NaN/inf on; the gateway masks them)."""
    msg = m.MAVLink_local_position_ned_message(5, math.inf, -3.4e38, math.nan, 0.0, 0.0, 0.0)
    out = Decoder().feed(bytes(msg.pack(encoder(1))), datagram=True)
    assert len(out) == 1 and math.isinf(out[0].x) and math.isnan(out[0].z)
