"""The decoder's fast path agrees with pymavlink packet for packet.

The reference is pymavlink's own robust ``parse_buffer`` on the same chunks. Streams are
drawn by hypothesis: random valid frames of fast-path and other messages (random payload
bytes, so NaN/inf floats, odd strings and MAVLink 2 truncated payloads all occur),
MAVLink 1 frames, signed frames, unknown ids, garbage between frames, bit flips and
truncations, cut into random TCP-like chunks or sent as datagrams. Then the SITL's
real bytes and any recorded .tlog under tests/fixtures.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.decode import FAST_MESSAGES, Decoder, dialect
from bridge.tlog import iter_tlog

m = dialect()
KEY = bytes(range(32))
FAST_IDS = [getattr(m, f"MAVLINK_MSG_ID_{n}") for n in FAST_MESSAGES]
OTHER_IDS = [m.MAVLINK_MSG_ID_COMMAND_LONG, m.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, m.MAVLINK_MSG_ID_PARAM_VALUE,
             m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION]
UNKNOWN_ID = 60123


def _crc(data: bytes) -> int:
    from pymavlink.generator.mavcrc import x25crc

    return x25crc(data).crc


def frame(msgid: int, payload: bytes, *, sysid: int = 1, compid: int = 1, seq: int = 0, v1: bool = False,
          signed_ts: int | None = None, link_id: int = 0, key: bytes = KEY) -> bytes:
    """A MAVLink frame built here, independently of the decoder (CRC with the dialect's crc_extra)."""
    cls = m.mavlink_map.get(msgid)
    extra = cls.crc_extra if cls is not None else 0
    if v1:
        hdr = struct.pack("<BBBBBB", 0xFE, len(payload), seq, sysid, compid, msgid)
    else:
        flags = 0x01 if signed_ts is not None else 0
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), flags, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    body = hdr + payload
    out = body + struct.pack("<H", _crc(body[1:] + bytes((extra,))))
    if signed_ts is not None and not v1:
        out += bytes((link_id,)) + signed_ts.to_bytes(6, "little")
        out += hashlib.sha256(key + out).digest()[:6]
    return out


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def assert_same_message(ref, got) -> None:
    assert type(ref) is type(got)
    va, vb = dict(vars(ref)), dict(vars(got))
    ha, hb = vars(va.pop("_header")), vars(vb.pop("_header"))
    assert ha == hb
    assert va.keys() == vb.keys(), set(va) ^ set(vb)
    for k in va:
        assert _same(va[k], vb[k]), (ref.get_type(), k, va[k], vb[k])
    assert ref.to_dict().keys() == got.to_dict().keys()
    assert got.get_msgbuf() == ref.get_msgbuf() and isinstance(got.get_msgbuf(), bytearray)
    assert (got.get_srcSystem(), got.get_srcComponent(), got.get_msgId(), got.get_type(), got.get_seq(), got.get_signed(),
            got.get_link_id()) == (ref.get_srcSystem(), ref.get_srcComponent(), ref.get_msgId(), ref.get_type(), ref.get_seq(),
                                   ref.get_signed(), ref.get_link_id())


def reference(chunks: list[bytes], datagram: bool, own: int = 255) -> tuple[list, Counter]:
    """pymavlink's robust parse_buffer, classified as the decoder's counters name it."""
    p = m.MAVLink(None, srcSystem=own, srcComponent=190)
    p.robust_parsing = True
    out, cnt = [], Counter()
    for ch in chunks:
        msgs = p.parse_buffer(ch) or []
        if datagram and p.buf_len() > 0:
            cnt["drop_truncated"] += 1
            p.buf, p.buf_index, p.expected_length = bytearray(), 0, m.HEADER_LEN_V1 + 2
        for x in msgs:
            cnt["rx_packets"] += 1
            if x.get_type() == "BAD_DATA":
                cnt["drop_bad_crc" if "CRC" in x.reason.upper() else "drop_malformed"] += 1
            elif x.get_type().startswith("UNKNOWN"):
                cnt["drop_unknown_msg"] += 1
            elif x.get_srcSystem() == own:
                cnt["drop_own_echo"] += 1
            else:
                out.append(x)
    return out, cnt


def check_agreement(chunks: list[bytes], datagram: bool) -> tuple[list, Decoder]:
    ref, cnt = reference(chunks, datagram)
    dec = Decoder()
    got = []
    for ch in chunks:
        got += dec.feed(ch, datagram=datagram)
    assert [x.get_type() for x in got] == [x.get_type() for x in ref]
    for a, b in zip(ref, got):
        assert_same_message(a, b)
    for k in ("rx_packets", "drop_bad_crc", "drop_malformed", "drop_unknown_msg", "drop_truncated", "drop_own_echo"):
        assert dec.counters[k] == cnt[k], (k, dec.counters[k], cnt[k])
    assert dec.counters["rx_ok"] == len(ref)
    return got, dec


@st.composite
def items(draw):
    kind = draw(st.sampled_from(["fast"] * 6 + ["other", "v1", "signed", "unknown", "garbage"]))
    if kind == "garbage":
        return draw(st.binary(min_size=1, max_size=40))
    v1_ids = [i for i in FAST_IDS + OTHER_IDS if i < 256]
    msgid = draw(st.sampled_from(v1_ids)) if kind == "v1" else draw(st.sampled_from(FAST_IDS)) if kind in ("fast", "signed") else (
        UNKNOWN_ID if kind == "unknown" else draw(st.sampled_from(OTHER_IDS)))
    size = m.mavlink_map[msgid].unpacker.size if msgid in m.mavlink_map else 30
    if kind == "v1":
        size = min(size, 255)
    payload = draw(st.binary(min_size=0 if kind != "v1" else size, max_size=size))
    sysid = draw(st.sampled_from([1, 2, 7, 200, 255]))
    f = frame(msgid, payload, sysid=sysid, compid=draw(st.sampled_from([1, 191])), seq=draw(st.integers(0, 255)), v1=kind == "v1",
              signed_ts=draw(st.integers(0, 2**48 - 1)) if kind == "signed" else None, link_id=draw(st.integers(0, 255)))
    mut = draw(st.sampled_from(["none"] * 5 + ["flip", "cut"]))
    if mut == "flip":
        b = bytearray(f)
        pos = draw(st.integers(0, len(b) - 1))
        b[pos] ^= 1 << draw(st.integers(0, 7))
        f = bytes(b)
    elif mut == "cut":
        f = f[: draw(st.integers(0, len(f) - 1))]
    return f


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(parts=st.lists(items(), min_size=1, max_size=25), cuts=st.lists(st.integers(1, 200), max_size=30), datagram=st.booleans())
def test_fast_path_agrees_with_pymavlink_on_fuzzed_streams(parts, cuts, datagram):
    if datagram:
        # datagrams: a few frames (or garbage) each, as a UDP peer would send them
        chunks, k = [], 0
        for c in cuts or [3]:
            chunks.append(b"".join(parts[k: k + 1 + c % 3]))
            k += 1 + c % 3
            if k >= len(parts):
                break
        if k < len(parts):
            chunks.append(b"".join(parts[k:]))
    else:
        stream = b"".join(parts)
        chunks, k = [], 0
        for c in cuts:
            if k >= len(stream):
                break
            chunks.append(stream[k: k + c])
            k += c
        if k < len(stream):
            chunks.append(stream[k:])
    check_agreement([c for c in chunks if c], datagram)


def test_fast_path_is_taken_and_nan_fields_are_delivered():
    nan = struct.pack("<f", math.nan)
    # HOME_POSITION as ArduPilot 4.7 sends it: valid lat/lon/alt, q = four NaNs
    home = m.MAVLink_home_position_message(473977420, 85455940, 488000, 0.0, 0.0, 0.0, [math.nan] * 4, 0.0, 0.0, 0.0)
    enc = m.MAVLink(None, srcSystem=3, srcComponent=1)
    pkts = [bytes(home.pack(enc)), frame(m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, struct.pack("<I", 5) + nan * 6, sysid=3)]
    got, dec = check_agreement(pkts, True)
    assert dec.counters["rx_fast"] == 2
    assert got[0].latitude == 473977420 and all(math.isnan(v) for v in got[0].q) and isinstance(got[0].q, list)
    assert math.isnan(got[1].x) and got[1].time_boot_ms == 5


def test_every_fast_message_round_trips_pymavlink_encoding():
    """Messages encoded by pymavlink with ordinary values (defaults from the class) decode equal."""
    enc = m.MAVLink(None, srcSystem=9, srcComponent=1)
    pkts = []
    for name in FAST_MESSAGES:
        cls = getattr(m, f"MAVLink_{name.lower()}_message")
        args = []
        for ft, alen in zip(cls.fieldtypes, [cls.array_lengths[cls.ordered_fieldnames.index(n)] for n in cls.fieldnames]):
            if ft == "char":
                args.append(b"hello")
            elif alen:
                args.append([1.5 if ft in ("float", "double") else 3] * alen)
            else:
                args.append(2.5 if ft in ("float", "double") else 1)
        pkts.append(bytes(cls(*args).pack(enc)))
        enc.seq += 1
    got, dec = check_agreement(pkts, True)
    assert dec.counters["rx_fast"] == len(FAST_MESSAGES)
    statustext = [g for g in got if g.get_type() == "STATUSTEXT"][0]
    assert statustext.text == "hello"


def _sitl_bytes(n: int = 5, steps: int = 30) -> list[bytes]:
    from sim.attacks import AttackConfig, BiasAttack
    from sim.sitl import SitlConfig, Swarm

    lms = tuple((float(3 * i), float(-2 * i), -2.5) for i in range(n))
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=(2,), attack=AttackConfig(BiasAttack(), malicious=(1,)),
                     peer_report_rate_hz=10.0, telemetry_rate_hz=20.0)
    sw = Swarm(cfg)
    encs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(n)]
    out = []
    for step in range(steps):
        for i, msg in sw.tick(step * 0.05):
            out.append(bytes(msg.pack(encs[i])))
            encs[i].seq = (encs[i].seq + 1) % 256
    return out


def test_agrees_on_the_sitl_swarm_bytes_per_packet_and_as_one_stream():
    pkts = _sitl_bytes()
    got, dec = check_agreement(pkts, True)
    assert dec.counters["rx_fast"] > 0.9 * len(pkts)
    check_agreement([b"".join(pkts)], False)


def _fixture_tlogs() -> list[Path]:
    root = Path(__file__).parent / "fixtures"
    return sorted(root.rglob("*.tlog")) if root.is_dir() else []


@pytest.mark.skipif(not _fixture_tlogs(), reason="no recorded .tlog under tests/fixtures")
@pytest.mark.parametrize("path", _fixture_tlogs(), ids=lambda p: p.name)
def test_agrees_on_recorded_logs(path):
    pkts = [pkt for _, pkt in iter_tlog(path, strict=False)]
    check_agreement(pkts, True)


def test_signed_frames_verify_and_forgeries_are_counted():
    """Signed frames through the decoder with a require policy: good ones pass with ``_signed``; a flipped
    signature, wrong key, replay and unsigned frame are dropped per reason."""
    from bridge.signing import SigningPolicy

    pol = SigningPolicy(KEY, timeline="log")
    dec = Decoder(signing=pol)
    hb = struct.pack("<IBBBBB", 0, 2, 12, 0, 0, 3)
    good = [frame(0, hb, sysid=4, signed_ts=1000 + k, link_id=2) for k in range(3)]
    bad_sig = bytearray(frame(0, hb, sysid=4, signed_ts=2000))
    bad_sig[-1] ^= 0x01
    wrong_key = frame(0, hb, sysid=4, signed_ts=2001, key=bytes(32))
    got = []
    for f in [good[0], good[1], bytes(bad_sig), wrong_key, good[1], frame(0, hb, sysid=4), good[2]]:
        got += dec.feed(f, datagram=True)
    c = dec.counters
    assert len(got) == 3 and all(g.get_signed() and g.get_link_id() == 2 for g in got)
    assert (c["drop_bad_signature"], c["drop_replayed"], c["drop_unsigned"], c["rx_signed"]) == (2, 1, 1, 3)


def test_agrees_on_a_recording_of_the_live_sitl(tmp_path):
    """Record what a udpin link admits from the project's SITL over loopback, then decode the recording both ways."""
    import asyncio
    import time

    from bridge.links import open_link
    from bridge.tlog import TlogWriter
    from sim.sitl import SitlConfig, SitlThread

    path = tmp_path / "sitl.tlog"

    async def main():
        with TlogWriter(path) as rec:
            link = await open_link("udpin://127.0.0.1:0", recorder=rec)
            try:
                cfg = SitlConfig(n_vehicles=3, udp_remote_base=link.local_port, udp_remote_stride=0, udp_local_base=0,
                                 landmarks_ned_m=((5.0, 0.0, -2.5),), peer_report_rate_hz=10.0)
                with SitlThread(cfg):
                    t_end = time.monotonic() + 10
                    while link.counters["rx_ok"] < 150 and time.monotonic() < t_end:
                        await asyncio.sleep(0.02)
            finally:
                link.close()

    asyncio.run(asyncio.wait_for(main(), 30))
    pkts = [pkt for _, pkt in iter_tlog(path)]
    assert len(pkts) >= 150
    got, dec = check_agreement(pkts, True)
    assert {"SWARM_PEER_REPORT", "GLOBAL_POSITION_INT", "HEARTBEAT"} <= {g.get_type() for g in got}


def test_nonfinite_fields_names_the_nan_fields():
    from bridge.decode import nonfinite_fields

    home = m.MAVLink_home_position_message(1, 2, 3, 0.0, math.inf, 0.0, [math.nan] * 4, 0.0, 0.0, 0.0)
    assert nonfinite_fields(home) == ("y", "q")
    assert nonfinite_fields(home, names=("latitude", "x")) == ()
    assert nonfinite_fields(m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)) == ()
