"""Decode throughput: the bridge's Decoder vs pymavlink's parse_buffer on the same bytes.

Candidates, timed on the same packets in interleaved rounds (one datagram per packet, a fresh
decoder per round):

- ``pymavlink``: the baseline, a robust-parsing dialect parser, one ``parse_buffer`` per packet;
- ``struct``: :class:`bridge.decode.Decoder` (the fast path: pure Python, precompiled ``struct``,
  native CRC via fastcrc) -- what the bridge uses;
- ``pymavlink_in_decoder``: the same Decoder with the fast path off (pymavlink per frame, our checks);
- ``numba``: framing + CRC of every frame in one numba-compiled scan per datagram, then the same
  message building as ``struct`` (numba is in the venv; skipped if missing), against
  ``struct_minimal``: the very same loop with the framing and CRC in Python -- the two differ only
  in that stage (neither has the Decoder's counters and checks, so compare them with each other);
- ``libmav``: Auterion's compiled C++ parser (``pip install libmav``): its Python binding parses
  only inside its own UDP runtime, so it is timed on the same bytes sent to it over loopback UDP,
  with a Python callback taking ``to_dict()`` of each message (skipped if not installed).

With signing: the same packets signed (bridge.signing.Signer); ours verifies with a ``require``
policy on the log's timeline, pymavlink with its secret key set (timestamp 0).

Workloads: the project's SITL swarm (``sim.sitl.Swarm``, N vehicles + N landmarks, 40 % liars)
at N = 9 (reports at 50 Hz) and N = 100 (10 Hz); a real-autopilot-like mix (~25 common message
types at ArduCopter-like rates, HOME_POSITION with NaN ``q``); every ``tests/fixtures/**/*.tlog``.

    python bench/decode.py --quick        # ~1-2 min on a loaded 2-core machine

Ends with one JSON line: per workload and candidate msgs/s (median, min, max over rounds) and the
ratio to pymavlink (median of per-round ratios).
"""

from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

KEY = bytes(range(100, 132))


# ---- workloads -------------------------------------------------------------------------------

def sitl_packets(n: int, seconds: float, report_hz: float, seed: int = 0) -> list[bytes]:
    import torch

    from bridge.decode import dialect
    from sim.attacks import AttackConfig, BiasAttack
    from sim.sitl import SitlConfig, Swarm

    m = dialect()
    g = torch.Generator().manual_seed(seed)
    lms = tuple(tuple(float(v) for v in row) for row in torch.cat([(torch.rand(n, 2, generator=g) * 2 - 1) * 10.0, torch.full((n, 1), -2.5)], 1))
    k = int(0.4 * n + 0.5)
    liars = tuple(range(2, 2 + k))
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=liars, attack=AttackConfig(BiasAttack(), malicious=tuple(s - 1 for s in liars)),
                     seed=seed, peer_report_rate_hz=report_hz, telemetry_rate_hz=20.0, tick_rate_hz=max(50.0, report_hz))
    sw = Swarm(cfg)
    encs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(n)]
    out = []
    dt = 1.0 / cfg.tick_rate_hz
    for step in range(int(seconds / dt)):
        for i, msg in sw.tick(step * dt):
            out.append(bytes(msg.pack(encs[i])))
            encs[i].seq = (encs[i].seq + 1) % 256
    return out


MIX = {  # message: Hz, roughly ArduCopter's default streams plus PX4-style extras
    "HEARTBEAT": 1, "SYS_STATUS": 2, "SYSTEM_TIME": 1, "GPS_RAW_INT": 5, "ATTITUDE": 10, "ATTITUDE_QUATERNION": 10,
    "GLOBAL_POSITION_INT": 10, "LOCAL_POSITION_NED": 10, "VFR_HUD": 5, "RAW_IMU": 5, "SCALED_IMU2": 5, "SCALED_PRESSURE": 5,
    "SERVO_OUTPUT_RAW": 5, "RC_CHANNELS": 5, "BATTERY_STATUS": 1, "HOME_POSITION": 0.5, "STATUSTEXT": 0.2,
    "MISSION_CURRENT": 1, "NAV_CONTROLLER_OUTPUT": 5, "POWER_STATUS": 1, "TIMESYNC": 1, "VIBRATION": 2,
    "EXTENDED_SYS_STATE": 1, "ALTITUDE": 5, "ESTIMATOR_STATUS": 2, "COMMAND_ACK": 0.1,
}


def _value(ft: str, rng: random.Random) -> object:
    if ft == "char":
        return b"PreArm: waiting for position estimate"[: rng.randint(5, 30)]
    if ft in ("float", "double"):
        return rng.gauss(0.0, 50.0)
    bits = int("".join(c for c in ft if c.isdigit()) or 8)
    hi = (1 << (bits - (0 if ft.startswith("u") else 1))) - 1
    return rng.randint(0, min(hi, 100000))


def mix_packets(n_vehicles: int, seconds: float, seed: int = 0) -> list[bytes]:
    from bridge.decode import dialect

    m = dialect()
    rng = random.Random(seed)
    sched = []
    for v in range(n_vehicles):
        for name, hz in MIX.items():
            for k in range(int(seconds * hz)):
                sched.append((k / hz + rng.random() * 0.01, v + 1, name))
    sched.sort()
    encs = {v: m.MAVLink(None, srcSystem=v, srcComponent=1) for v in range(1, n_vehicles + 1)}
    out = []
    for _, sysid, name in sched:
        cls = getattr(m, f"MAVLink_{name.lower()}_message")
        args = []
        for fname, ft in zip(cls.fieldnames, cls.fieldtypes):
            alen = cls.array_lengths[cls.ordered_fieldnames.index(fname)]
            if ft == "char":
                args.append(_value(ft, rng))
            elif alen:
                args.append([math.nan] * alen if (name == "HOME_POSITION" and fname == "q") else [_value(ft, rng) for _ in range(alen)])
            else:
                args.append(_value(ft, rng))
        enc = encs[sysid]
        out.append(bytes(cls(*args).pack(enc)))
        enc.seq = (enc.seq + 1) % 256
    return out


def fixture_packets() -> dict[str, list[bytes]]:
    from bridge.tlog import iter_tlog

    root = Path(__file__).resolve().parents[1] / "tests" / "fixtures"
    out = {}
    for p in sorted(root.rglob("*.tlog")) if root.is_dir() else []:
        pkts = [pk for _, pk in iter_tlog(p, strict=False)]
        if pkts:
            out[f"recorded:{p.name}"] = pkts
    return out


def signed(pkts: list[bytes]) -> list[bytes]:
    from bridge.decode import dialect
    from bridge.signing import Signer

    m = dialect()
    signers: dict[int, Signer] = {}
    t = [1.7e9]

    def clock() -> float:
        t[0] += 1e-4
        return t[0]

    out = []
    for p in pkts:
        if p[0] != 0xFD:
            out.append(p)
            continue
        s = signers.setdefault(p[5], Signer(KEY, clock=clock))
        cls = m.mavlink_map[p[7] | p[8] << 8 | p[9] << 16]
        out.append(s.sign(p, cls.crc_extra))
    return out


# ---- candidates --------------------------------------------------------------------------------

def run_pymavlink(pkts: list[bytes], key: bytes | None) -> int:
    from bridge.decode import dialect

    m = dialect()
    p = m.MAVLink(None, srcSystem=255, srcComponent=190)
    p.robust_parsing = True
    if key is not None:
        p.signing.secret_key = key
    n = 0
    for d in pkts:
        for msg in p.parse_buffer(d) or ():
            if msg._type != "BAD_DATA":
                n += 1
    return n


def run_decoder(pkts: list[bytes], key: bytes | None, fast: bool = True) -> int:
    from bridge.decode import Decoder
    from bridge.signing import SigningPolicy

    dec = Decoder(signing=SigningPolicy(key, timeline="log") if key else None, fast=fast)
    n = 0
    for d in pkts:
        n += len(dec.feed(d, datagram=True))
    return n


_NUMBA = None


def _numba_scan():
    """A numba frame scanner: per frame (start, length, kind) with the CRC of fast-path frames checked.
    kind: 0 garbage run, 1 fast frame CRC ok, 2 fast frame bad CRC, 3 other frame (pymavlink decodes it),
    4 bad incompat flags; returns (frames, bytes consumed)."""
    global _NUMBA
    if _NUMBA is not None:
        return _NUMBA
    import numba
    import numpy as np

    @numba.njit(cache=False, nogil=True)
    def scan(buf, ids, extras, out):
        n = buf.shape[0]
        i = 0
        k = 0
        while i < n:
            b = buf[i]
            if b != 0xFD and b != 0xFE:
                j = i + 1
                while j < n and buf[j] != 0xFD and buf[j] != 0xFE:
                    j += 1
                out[k, 0], out[k, 1], out[k, 2] = i, j - i, 0
                k += 1
                i = j
                continue
            if n - i < 3:
                break
            mlen = buf[i + 1]
            if b == 0xFD:
                flags = buf[i + 2]
                flen = mlen + (25 if flags & 1 else 12)
            else:
                flags = 0
                flen = mlen + 8
            if n - i < flen:
                break
            kind = 3
            if b == 0xFD:
                if flags & 0xFE:
                    kind = 4
                else:
                    mid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
                    pos = np.searchsorted(ids, mid)
                    if pos < ids.shape[0] and ids[pos] == mid:
                        crc = 0xFFFF
                        for q in range(i + 1, i + 10 + mlen + 1):
                            x = buf[q] if q < i + 10 + mlen else extras[pos]
                            x ^= crc & 0xFF
                            x = (x ^ (x << 4)) & 0xFF
                            crc = ((crc >> 8) ^ (x << 8) ^ (x << 3) ^ (x >> 4)) & 0xFFFF
                        got = buf[i + 10 + mlen] | (buf[i + 11 + mlen] << 8)
                        kind = 1 if crc == got else 2
            out[k, 0], out[k, 1], out[k, 2] = i, flen, kind
            k += 1
            i += flen
        return k, i

    _NUMBA = scan
    return scan


def run_numba(pkts: list[bytes], key: bytes | None) -> int:
    """Numba framing/CRC + the struct path's message building (signing is not measured here)."""
    import numpy as np

    from bridge.decode import _plans, dialect

    m = dialect()
    plans = _plans(m)
    ids = np.array(sorted(plans), dtype=np.int64)
    extras = np.array([plans[i].crc_extra for i in ids], dtype=np.int64)
    scan = _numba_scan()
    parser = m.MAVLink(None, 255, 190)
    Header = m.MAVLink_header
    out = np.zeros((512, 3), dtype=np.int64)
    n = 0
    for d in pkts:
        k, _ = scan(np.frombuffer(d, dtype=np.uint8), ids, extras, out)
        for r in range(k):
            start, flen, kind = out[r].tolist()
            if kind == 1:
                mlen = d[start + 1]
                plan = plans[d[start + 7] | d[start + 8] << 8 | d[start + 9] << 16]
                end = start + 10 + mlen
                t = plan.unpack_from(d, start + 10) if mlen >= plan.csize else plan.unpack_from(d[start + 10:end] + plan.zeros[mlen:])
                mbuf = bytearray(d[start:start + flen])
                plan.make(t, mbuf, d[end] | d[end + 1] << 8,
                          Header(plan.msgid, d[start + 2], d[start + 3], mlen, d[start + 4], d[start + 5], d[start + 6]), end - start)
                n += 1
            elif kind == 3:
                try:
                    msg = parser.decode(bytearray(d[start:start + flen]))
                    n += not msg._type.startswith("UNKNOWN")
                except Exception:
                    pass
    return n


def run_struct_minimal(pkts: list[bytes], key: bytes | None) -> int:
    """The ``numba`` candidate's loop with the framing and CRC in Python (fastcrc): the two differ only
    in that stage (neither counts, checks sysids or signatures as the Decoder does)."""
    from bridge.decode import _crc16, _plans, dialect

    m = dialect()
    plans = _plans(m)
    parser = m.MAVLink(None, 255, 190)
    Header = m.MAVLink_header
    n = 0
    for d in pkts:
        i, L = 0, len(d)
        mv = memoryview(d)
        while i < L:
            b = d[i]
            if b != 0xFD and b != 0xFE:
                i += 1
                while i < L and d[i] != 0xFD and d[i] != 0xFE:
                    i += 1
                continue
            if L - i < 3:
                break
            mlen = d[i + 1]
            flen = mlen + ((25 if d[i + 2] & 1 else 12) if b == 0xFD else 8)
            if L - i < flen:
                break
            start, i = i, i + flen
            plan = plans.get(d[start + 7] | d[start + 8] << 8 | d[start + 9] << 16) if b == 0xFD and not d[start + 2] & 0xFE else None
            if plan is not None:
                end = start + 10 + mlen
                crc = d[end] | d[end + 1] << 8
                if _crc16(plan.extra, _crc16(mv[start + 1:end])) != crc:
                    continue
                t = plan.unpack_from(d, start + 10) if mlen >= plan.csize else plan.unpack_from(d[start + 10:end] + plan.zeros[mlen:])
                mbuf = bytearray(mv[start:i])
                plan.make(t, mbuf, crc, Header(plan.msgid, d[start + 2], d[start + 3], mlen, d[start + 4], d[start + 5], d[start + 6]),
                          end - start)
                n += 1
            elif b == 0xFE or not d[start + 2] & 0xFE:
                try:
                    msg = parser.decode(bytearray(mv[start:i]))
                    n += not msg._type.startswith("UNKNOWN")
                except Exception:
                    pass
        mv.release()
    return n


def run_libmav(pkts: list[bytes], key: bytes | None, timeout_s: float = 30.0) -> tuple[int, float] | None:
    """Send the packets to libmav's UDP runtime on loopback; (messages delivered to Python, seconds)."""
    try:
        import libmav
    except ImportError:
        return None
    import os
    import re
    import socket
    import threading

    import pymavlink

    ms = libmav.MessageSet(os.path.join(os.path.dirname(pymavlink.__file__), "dialects", "v20", "common.xml"))
    xml = (Path(__file__).resolve().parents[1] / "sim" / "sitl" / "swarmguard.xml").read_text()
    ms.add_from_xml_string(re.sub(r"<include>.*?</include>", "", xml))
    got = [0]
    t_last = [0.0]
    done = threading.Event()
    total = len(pkts)

    def on_msg(msg) -> None:
        msg.to_dict()
        got[0] += 1
        t_last[0] = time.perf_counter()
        if got[0] >= total:
            done.set()

    conns = []

    def on_conn(c) -> None:
        conns.append(c)
        c.add_message_callback(on_msg)

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(5.0)
    hb = ms.create("HEARTBEAT")
    hb.set_from_dict({"type": 6, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4, "mavlink_version": 3})
    cli = libmav.UDPClient("127.0.0.1", s.getsockname()[1])
    rt = libmav.NetworkRuntime(libmav.Identifier(250, 1), ms, hb, cli)
    rt.on_connection(on_conn)
    try:
        _, addr = s.recvfrom(2048)
        t0 = time.perf_counter()
        for k, d in enumerate(pkts):
            s.sendto(d, addr)
            if k % 64 == 63:
                time.sleep(0)  # let the runtime's thread take the GIL for its callbacks
        done.wait(timeout_s)
        return got[0], max(t_last[0] - t0, 1e-9)
    finally:
        rt.stop()
        s.close()


def profile() -> dict:
    """Where the fast path's time goes for one GLOBAL_POSITION_INT and one SWARM_PEER_REPORT datagram:
    µs of CPU per call of each stage (timeit, best of 5, process time), next to the whole ``feed`` and
    pymavlink's ``parse_buffer`` of the same bytes."""
    import timeit

    from bridge.decode import Decoder, _crc16, _plans, dialect

    m = dialect()
    plans = _plans(m)
    enc = m.MAVLink(None, 1, 1)
    frames = {"GLOBAL_POSITION_INT": bytes(m.MAVLink_global_position_int_message(1, 473977420, 85455940, 488000, 2500, 1, 2, 3, 9000).pack(enc)),
              "SWARM_PEER_REPORT": bytes(m.MAVLink_swarm_peer_report_message(5, 0, 0, 1, 16, list(range(16)), [1.5] * 16, [2.5] * 16,
                                                                              [-0.5] * 16).pack(enc))}

    def us(f, n: int = 20000) -> float:
        return round(min(timeit.repeat(f, number=n, repeat=5, timer=time.process_time)) / n * 1e6, 3)

    out = {}
    for name, fr in frames.items():
        plan = plans[fr[7] | fr[8] << 8 | fr[9] << 16]
        mlen, end = fr[1], 10 + fr[1]
        mv = memoryview(fr)
        t = plan.unpack_from(fr[10:end] + plan.zeros[mlen:])
        mb = bytearray(fr)
        dec = Decoder()
        p = m.MAVLink(None, 255, 190)
        p.robust_parsing = True
        out[name] = {"feed_total": us(lambda: dec.feed(fr, True)), "pymavlink_parse_buffer": us(lambda: p.parse_buffer(fr)),
                     "call_overhead_empty_feed": us(lambda: dec.feed(b"", True)), "crc": us(lambda: _crc16(plan.extra, _crc16(mv[1:end]))),
                     "unpack": us(lambda: plan.unpack_from(fr[10:end] + plan.zeros[mlen:])), "build_object": us(lambda: plan.make(t, mb, 5, None, end)),
                     "header_object": us(lambda: m.MAVLink_header(33, 0, 0, mlen, 1, 1, 1)), "frame_copy": us(lambda: bytearray(mv[0:len(fr)]))}
    return out


CANDIDATES = {"pymavlink": run_pymavlink, "struct": run_decoder, "pymavlink_in_decoder": lambda p, k: run_decoder(p, k, fast=False),
              "struct_minimal": run_struct_minimal, "numba": run_numba}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer packets and rounds")
    ap.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 5 quick, 11 full)")
    ap.add_argument("--profile", action="store_true", help="only the per-stage profile of the fast path (one JSON line)")
    args = ap.parse_args()
    if args.profile:
        print(json.dumps({"bench": "decode_profile", "unit": "us of CPU per call (best of 5)", "results": profile()}))
        return
    rounds = args.rounds or (5 if args.quick else 11)
    secs = 0.5 if args.quick else 2.0
    try:
        import numba  # noqa: F401
    except ImportError:
        CANDIDATES.pop("numba")
    print("building workloads...", file=sys.stderr)
    workloads = {"sitl_N9_50Hz": sitl_packets(9, secs, 50.0), "sitl_N100_10Hz": sitl_packets(100, secs / 2, 10.0),
                 "autopilot_mix_N9": mix_packets(9, 8 * secs)}
    workloads.update(fixture_packets())
    if "numba" in CANDIDATES:
        run_numba(workloads["sitl_N9_50Hz"][:50], None)  # compile outside the timing
    results = {}
    for wname, pkts in workloads.items():
        for sig in (False, True):
            data = signed(pkts) if sig else pkts
            key = KEY if sig else None
            names = [c for c in CANDIDATES if not (sig and c in ("numba", "struct_minimal"))]
            counts = {c: CANDIDATES[c](data[:200], key) for c in names}  # warm up + agreement on the accepted count
            times: dict[str, list[float]] = {c: [] for c in names}
            for r in range(rounds):
                order = names[r % len(names):] + names[: r % len(names)]
                for c in order:
                    t0 = time.perf_counter()
                    counts[c] = CANDIDATES[c](data, key)
                    times[c].append(time.perf_counter() - t0)
            base = times["pymavlink"]
            row = {"packets": len(data), "signed": sig}
            for c in names:
                rate = [len(data) / t for t in times[c]]
                ratio = [b / t for b, t in zip(base, times[c])]
                row[c] = {"msgs_per_s_median": round(statistics.median(rate)), "msgs_per_s_min": round(min(rate)),
                          "msgs_per_s_max": round(max(rate)), "us_per_packet": round(1e6 / statistics.median(rate), 3),
                          "ratio_to_pymavlink": round(statistics.median(ratio), 3), "accepted": counts[c]}
            if not sig:
                lm = run_libmav(data, None)
                if lm is not None:
                    n_got, secs_lm = lm
                    row["libmav"] = {"msgs_per_s": round(n_got / secs_lm), "delivered": n_got, "of": len(data),
                                     "note": "over loopback UDP into libmav's runtime, Python callback with to_dict(); one round; rate = delivered / time to the last one"}
            results[f"{wname}{'_signed' if sig else ''}"] = row
            print(f"{wname}{' signed' if sig else ''}: " + ", ".join(
                f"{c} {row[c]['us_per_packet']} us ({row[c]['ratio_to_pymavlink']}x)" for c in names), file=sys.stderr)
    print(json.dumps({"bench": "decode", "quick": args.quick, "rounds": rounds, "unit": "msgs/s (one datagram per packet)",
                      "baseline": "pymavlink 2.4 parse_buffer of the same bytes (robust parsing; signed: secret key set)",
                      "results": results}))


if __name__ == "__main__":
    main()
