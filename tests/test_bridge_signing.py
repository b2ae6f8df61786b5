"""MAVLink 2 signing: key files, sign/verify per the spec, rejections per reason on real loopback
sockets, and interop with pymavlink's own signing (gateway links and the signed SITL)."""

from __future__ import annotations

import asyncio
import hashlib
import os
import socket
import struct
import time
import warnings

import pytest
from pymavlink import mavutil

from bridge.links import dialect, open_link
from bridge.signing import (NEW_STREAM_WINDOW, KeyFileWarning, Signer, SigningError, SigningPolicy, Verifier, load_key,
                            parse_key, passphrase_to_key, timestamp_from_unix)
from bridge.tlog import TlogWriter, read_tlog

m = dialect()
KEY = hashlib.sha256(b"test-swarm").digest()
PASS = "correct-horse-battery"


def _hb_frame(sysid: int = 1, compid: int = 1, seq: int = 0) -> bytes:
    enc = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enc.seq = seq
    return bytes(m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(enc))


def _signed(signer: Signer, sysid: int = 1, seq: int = 0) -> bytes:
    return signer.sign(_hb_frame(sysid, seq=seq), m.MAVLink_heartbeat_message.crc_extra)


# ---- key files -------------------------------------------------------------------------------


def _write(tmp_path, name, data: bytes, mode: int = 0o600):
    p = tmp_path / name
    p.write_bytes(data)
    os.chmod(p, mode)
    return p


def test_key_file_formats_and_mavproxys_passphrase_rule(tmp_path):
    expected = hashlib.sha256(PASS.encode("ascii")).digest()  # MAVProxy: sha256 of the passphrase's ASCII bytes
    assert load_key(_write(tmp_path, "pass.key", (PASS + "\n").encode())) == expected
    assert passphrase_to_key(PASS) == expected
    try:  # and MAVProxy's own function, where it imports here
        from MAVProxy.modules.mavproxy_signing import SigningModule

        assert SigningModule.passphrase_to_key(None, PASS) == expected
    except ImportError:  # pragma: no cover
        pass
    raw = bytes(range(32))
    assert load_key(_write(tmp_path, "raw.key", raw)) == raw
    assert load_key(_write(tmp_path, "hex.key", (raw.hex() + "\n").encode())) == raw
    assert load_key(_write(tmp_path, "HEX.key", ("  " + raw.hex().upper() + "\r\n\n").encode())) == raw
    assert parse_key(b"deadbeef")[1] == "passphrase"  # short hex-looking words are passphrases
    for data, word in [(b"", "empty"), (b"\n \n", "whitespace"), (b"one\ntwo\n", "2 non-empty lines"), (b"two words\n", "whitespace"),
                       (raw + b"\x00", "exactly 32"), (raw.hex()[:-1].encode(), "mistyped hex"), ("pässword".encode(), "exactly 32")]:
        with pytest.raises(SigningError, match=word):
            load_key(_write(tmp_path, "bad.key", data))
    with pytest.raises(SigningError, match="cannot read"):
        load_key(tmp_path / "missing.key")
    with pytest.raises(SigningError, match="not a regular file"):
        load_key(tmp_path)


def test_world_readable_key_file_warns(tmp_path):
    p = _write(tmp_path, "open.key", PASS.encode(), mode=0o644)
    with pytest.warns(KeyFileWarning, match="chmod 600"):
        load_key(p)
    os.chmod(p, 0o600)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_key(p)


def test_policy_modes_and_flag_errors(tmp_path):
    assert SigningPolicy().mode == "off" and SigningPolicy().signer() is None
    assert SigningPolicy(KEY).mode == "require" and SigningPolicy(KEY, allow_unsigned=True).mode == "accept_unsigned"
    with pytest.raises(SigningError, match="needs"):
        SigningPolicy.from_key_file(None, allow_unsigned=True)
    with pytest.raises(SigningError, match="32 bytes"):
        SigningPolicy(b"short")


# ---- sign / verify --------------------------------------------------------------------------


def test_signed_frames_match_pymavlinks_signing_and_timestamps_increase():
    t = [1_700_000_000.0]
    s = Signer(KEY, link_id=3, clock=lambda: t[0])
    a, b = _signed(s), _signed(s)
    ta, tb = int.from_bytes(a[-12:-6], "little"), int.from_bytes(b[-12:-6], "little")
    assert ta == timestamp_from_unix(t[0]) and tb == ta + 1 and a[-13] == 3  # strictly increasing on a stuck clock
    # pymavlink signs the same frame the same way (same key, link id, timestamp)
    enc = m.MAVLink(None, srcSystem=1, srcComponent=1)
    enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.link_id, enc.signing.timestamp = KEY, True, 3, ta
    assert bytes(m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(enc)) == a
    # and pymavlink verifies ours
    p = m.MAVLink(None, 255, 190)
    p.signing.secret_key = KEY
    got = p.parse_buffer(a + b)
    assert [g.get_type() for g in got] == ["HEARTBEAT", "HEARTBEAT"] and all(g.get_signed() for g in got)


def test_far_future_forgery_never_locks_out_honest_traffic():
    clock = [1_700_000_000.0]
    v = Verifier(KEY, clock=lambda: clock[0])
    honest = Signer(KEY, clock=lambda: clock[0])
    assert v.verify(_signed(honest)) is None
    forged = bytearray(_signed(honest))
    forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")  # far-future timestamp, signature not recomputable without the key
    assert v.verify(bytes(forged)) == "bad_signature"
    for _ in range(5):
        clock[0] += 0.01
        assert v.verify(_signed(honest)) is None
    # pymavlink's own check has the flaw: the same forgery locks the honest stream out there
    p = m.MAVLink(None, 255, 190)
    p.robust_parsing = True
    p.signing.secret_key = KEY
    p.signing.timestamp = timestamp_from_unix(clock[0])
    late = [_signed(honest) for _ in range(3)]
    assert [x.get_type() for x in p.parse_buffer(bytes(forged) + b"".join(late))] == ["BAD_DATA"] * 4


def test_verifier_reasons_replay_stale_and_log_timeline():
    now = 1_700_000_000.0
    v = Verifier(KEY, clock=lambda: now)
    s = Signer(KEY, clock=lambda: now)
    f = _signed(s)
    assert v.verify(f) is None and v.verify(f) == "replayed"
    assert v.verify(_hb_frame()) == "unsigned"
    old = Signer(KEY, link_id=1, clock=lambda: now - 61)  # a new stream over a minute behind
    assert v.verify(_signed(old)) == "stale_stream"
    recent = Signer(KEY, link_id=2, clock=lambda: now - 30)
    assert v.verify(_signed(recent)) is None
    assert v.counters == {"ok": 2, "unsigned": 1, "bad_signature": 0, "replayed": 1, "stale_stream": 1}
    assert NEW_STREAM_WINDOW == 6_000_000
    # a log recorded an hour ago: too old on the live timeline, fine on its own
    frames = [_signed(old) for _ in range(3)]
    live = Verifier(KEY, clock=lambda: now + 3600)
    assert live.verify(frames[0]) == "stale_stream"
    log = Verifier(KEY, timeline="log")
    assert [log.verify(x) for x in frames] == [None] * 3 and log.verify(frames[1]) == "replayed"


def test_stream_table_is_bounded():
    v = Verifier(KEY, timeline="log", max_streams=8)
    for sysid in range(1, 40):
        assert v.verify(_signed(Signer(KEY, clock=lambda: 1e9), sysid=sysid)) is None
    assert len(v.streams) == 8


# ---- on real sockets --------------------------------------------------------------------------


async def _wait(cond, timeout_s: float = 5.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < t_end:
        await asyncio.sleep(0.01)


def test_gateway_link_rejects_each_forgery_by_reason_and_keeps_the_honest_stream():
    async def main():
        got = []
        link = await open_link("udpin://127.0.0.1:0", lambda msg, t, lk: got.append(msg), signing=SigningPolicy(KEY))
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        addr = ("127.0.0.1", link.local_port)
        try:
            honest = Signer(KEY)
            first = _signed(honest)
            corrupted = bytearray(_signed(honest))
            corrupted[-3] ^= 0x40
            wrong_key = _signed(Signer(hashlib.sha256(b"other").digest()))
            forged = bytearray(_signed(honest))
            forged[-12:-6] = (2**48 - 2).to_bytes(6, "little")
            for pkt in (first, bytes(corrupted), _hb_frame(), wrong_key, first, bytes(forged)):
                tx.sendto(pkt, addr)
            for k in range(5):  # honest traffic after the forgery
                tx.sendto(_signed(honest, seq=k + 1), addr)
            await _wait(lambda: len(got) >= 6 and link.counters["rx_packets"] >= 11)
            c = link.counters
            assert len(got) == 6 and all(g.get_signed() for g in got)
            assert (c["drop_bad_signature"], c["drop_unsigned"], c["drop_replayed"], c["rx_signed"]) == (3, 1, 1, 6)
        finally:
            tx.close()
            link.close()

    asyncio.run(asyncio.wait_for(main(), 20))


def test_interop_pymavlink_setup_signing_with_gateway_links_both_ways():
    async def main():
        got = []
        link = await open_link("udpin://127.0.0.1:0", lambda msg, t, lk: got.append(msg), signing=SigningPolicy(KEY))
        loop = asyncio.get_running_loop()
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{link.local_port}", source_system=7, source_component=1, dialect="swarmguard")
        bad = mavutil.mavlink_connection(f"udpout:127.0.0.1:{link.local_port}", source_system=8, source_component=1, dialect="swarmguard")
        try:
            conn.setup_signing(KEY, sign_outgoing=True)
            bad.setup_signing(hashlib.sha256(b"not the key").digest(), sign_outgoing=True)
            for _ in range(3):
                conn.mav.heartbeat_send(2, 12, 0, 0, 4)
                bad.mav.heartbeat_send(2, 12, 0, 0, 4)
            await _wait(lambda: len(got) >= 3 and link.counters["drop_bad_signature"] >= 3)
            assert [g.get_srcSystem() for g in got] == [7, 7, 7] and all(g.get_signed() for g in got)
            assert link.counters["drop_bad_signature"] == 3
            # our link answers, signed; pymavlink verifies it with its own check
            assert link.send(m.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 7)
            msg = await loop.run_in_executor(None, lambda: conn.recv_match(type="COMMAND_LONG", blocking=True, timeout=5))
            assert msg is not None and msg.get_signed() and msg.get_srcSystem() == 255 and link.counters["tx_signed"] == 1
        finally:
            conn.close()
            bad.close()
            link.close()

    asyncio.run(asyncio.wait_for(main(), 30))


def test_interop_pymavlink_with_the_signed_sitl():
    from sim.sitl import SitlConfig, SitlThread
    from sim.sitl.net import free_port_block

    base = free_port_block(1)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base}", source_system=255, source_component=190, dialect="swarmguard")
    conn.setup_signing(KEY, sign_outgoing=True)
    cfg = SitlConfig(n_vehicles=1, udp_remote_base=base, udp_local_base=0)
    try:
        with SitlThread(cfg, signing=SigningPolicy(KEY)) as sitl:
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
            assert hb is not None and hb.get_signed() and hb.get_srcSystem() == 1
            port = sitl.ports[0]
            raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                unsigned = bytes(m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(m.MAVLink(None, 255, 190)))
                forged = bytearray(Signer(hashlib.sha256(b"x").digest()).sign(unsigned, m.MAVLink_command_long_message.crc_extra))
                raw.sendto(unsigned, ("127.0.0.1", port))
                raw.sendto(bytes(forged), ("127.0.0.1", port))
                t_end = time.monotonic() + 5
                c = {}
                while time.monotonic() < t_end:
                    c = sitl.call(lambda s: s.all_counters())
                    if c["rx_unsigned"] >= 1 and c["rx_bad_signature"] >= 1:
                        break
                    time.sleep(0.02)
                assert c["rx_unsigned"] == 1 and c["rx_bad_signature"] == 1 and c["vehicle_commands"] == 0
            finally:
                raw.close()
            # a signed command from pymavlink is accepted and acked (signed)
            conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
            assert ack is not None and ack.get_signed()
            assert sitl.call(lambda s: s.all_counters())["vehicle_commands"] >= 1
    finally:
        conn.close()


def test_gateway_link_and_signed_sitl_talk_and_a_signed_log_verifies_later(tmp_path):
    from bridge.decode import Decoder
    from sim.sitl import SitlConfig, SitlThread

    async def main():
        got = []
        rec = TlogWriter(tmp_path / "signed.tlog")
        link = await open_link("udpin://127.0.0.1:0", lambda msg, t, lk: got.append(msg), signing=SigningPolicy(KEY), recorder=rec)
        try:
            cfg = SitlConfig(n_vehicles=2, udp_remote_base=link.local_port, udp_remote_stride=0, udp_local_base=0)
            loop = asyncio.get_running_loop()
            with SitlThread(cfg, signing=SigningPolicy(KEY)) as sitl:
                await _wait(lambda: {1, 2} <= set(link.routes) and len(got) > 20)
                assert link.send(m.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 2)
                await _wait(lambda: any(g.get_type() == "COMMAND_ACK" for g in got))
                c = await loop.run_in_executor(None, lambda: sitl.call(lambda s: s.all_counters()))
            assert c["vehicle_commands"] >= 1 and c["rx_unsigned"] == 0
            assert link.counters["rx_signed"] == len(got) and link.counters["drop_unsigned"] == 0
        finally:
            link.close()
            rec.close()

    asyncio.run(asyncio.wait_for(main(), 30))
    recs = read_tlog(tmp_path / "signed.tlog")
    vehicle_pkts = [p for _, p in recs if p[5] != 255]
    later = 1e10  # "much later": the live timeline would call every stream too old
    live = Decoder(signing=SigningPolicy(KEY, clock=lambda: later))
    log = Decoder(signing=SigningPolicy(KEY, timeline="log"))
    wrong = Decoder(signing=SigningPolicy(bytes(32), timeline="log"))
    n_live = sum(len(live.feed(p, True)) for p in vehicle_pkts)
    n_log = sum(len(log.feed(p, True)) for p in vehicle_pkts)
    n_wrong = sum(len(wrong.feed(p, True)) for p in vehicle_pkts)
    assert n_live == 0 and n_log == len(vehicle_pkts) > 20 and n_wrong == 0
    assert live.counters["drop_stale_stream"] >= 1 and wrong.counters["drop_bad_signature"] == len(vehicle_pkts)
    assert struct.unpack("<B", bytes([recs[0][1][2] & 1]))[0] == 1  # recorded as signed frames


# ---- flags -------------------------------------------------------------------------------------


def test_signing_flags_are_checked_before_anything_starts(tmp_path):
    from typer.testing import CliRunner

    from bridge.cli import app

    bad = _write(tmp_path, "bad.key", b"a b c\n")
    good = _write(tmp_path, "good.key", PASS.encode())
    r = CliRunner()
    for args, word in [(["gateway", "udpin://127.0.0.1:0", "--signing-key-file", str(bad)], "whitespace"),
                       (["gateway", "udpin://127.0.0.1:0", "--allow-unsigned"], "--allow-unsigned needs"),
                       (["fly", "udpin://127.0.0.1:0", "--signing-key-file", str(tmp_path / "none.key")], "cannot read"),
                       (["sitl", "--require-signing", "--udp-local-base", "0"], "--require-signing needs"),
                       (["sitl", "--signing-key-file", str(bad), "--udp-local-base", "0"], "--signing-key-file")]:
        res = r.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert word in " ".join(res.output.split()), (args, res.output)
    res = r.invoke(app, ["sitl", "-n", "1", "--udp-local-base", "0", "--signing-key-file", str(good), "--require-signing", "--duration", "0.3"])
    assert res.exit_code == 0, res.output
    assert "MAVLink 2 signing: require" in res.output
