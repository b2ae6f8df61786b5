"""The figures of docs/reliability.md: the gateway's and fly's issue-10 probes, socket-free on the SITL's real bytes.

Every probe is the one the test suite checks (tests/test_bridge_reliability.py, test_bridge_failsafe.py,
test_bridge_fuzz.py), run at a fixed seed and measured:

- fuzz: seeded random bytes, bit-flipped and truncated real frames, and well-formed messages with random field
  values (NaN, inf, float32 extremes, any integer) from real and invented sysids, interleaved with a 3-vehicle
  swarm's traffic, through ``Decoder`` + ``Gateway``: packets fuzzed, exceptions, non-finite / out-of-bound fused
  values, drops by reason;
- the majority verdict on N = 5 and 10 vehicles with 20 / 40 / 60 % liars under the paper's bias, a 30 m collusion
  and the paper's replacement: cycles with a trustworthy majority, false suspects (honest vehicles ever named),
  liars named, honest receivers' consensus error vs the SITL truth;
- junk chunks with an honest sysid and four invented sysids: fused cycles identical to the clean run or not;
- fly on silent input / on one vehicle's stale telemetry (lock-step, simulated seconds): time to hold, to the end
  of the setpoint stream, to the PX4 offboard-loss failsafe.

    python bench/reliability.py --quick      # ~2-4 min on a loaded 2-core machine

Ends with ONE JSON line (figures with units).
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def fuzz(rounds: int, events: int, seed: int) -> dict:
    from bridge.gateway import Gateway, GatewayConfig
    from bridge.links import Decoder
    from bridge_harness import ORIGIN, encoder, m
    from sim.sitl import SitlConfig, Swarm

    rng = np.random.default_rng(seed)
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=((5.0, 0.0, -2.5), (0.0, 5.0, -2.5)))
    sw = Swarm(cfg)
    encs = [encoder(i + 1) for i in range(3)]
    base = []
    for k in range(40):
        t = k * 0.05 + 1e-9
        for i, msg in sw.tick(t):
            base.append((t, bytes(msg.pack(encs[i]))))
            encs[i].seq = (encs[i].seq + 1) % 256
    f32 = np.array([math.nan, math.inf, -math.inf, 3.4028235e38, -3.4028235e38, 1e30, 0.0, 1e-45, 5000.0], dtype=np.float64)

    def rf():
        return float(f32[rng.integers(len(f32))]) if rng.random() < 0.5 else float(rng.normal(0, 50))

    def ri(bits, signed=False):
        lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else (0, 2 ** bits - 1)
        return int(rng.integers(lo, hi, endpoint=True))

    def crafted():
        k = rng.integers(6)
        tb = ri(32) if rng.random() < 0.3 else int(rng.integers(0, 2500))
        if k == 0:
            return m.MAVLink_heartbeat_message(int(rng.integers(0, 44)), int(rng.integers(0, 21)), ri(8), ri(32), ri(8), 3)
        if k == 1:
            return m.MAVLink_global_position_int_message(tb, ri(32, True), ri(32, True), ri(32, True), ri(32, True), ri(16, True), ri(16, True), ri(16, True), ri(16))
        if k == 2:
            return m.MAVLink_local_position_ned_message(tb, rf(), rf(), rf(), rf(), rf(), rf())
        if k == 3:
            return m.MAVLink_home_position_message(ri(32, True), ri(32, True), ri(32, True), rf(), rf(), rf(), [rf() for _ in range(4)], 0.0, 0.0, 0.0, 0)
        if k == 4:
            return m.MAVLink_gps_raw_int_message(0, ri(8), ri(32, True), ri(32, True), ri(32, True), 100, 100, 0, 0, 10)
        return m.MAVLink_swarm_peer_report_message(tb, int(rng.integers(0, 4)), int(rng.integers(0, 5)), int(rng.integers(0, 5)), int(rng.integers(0, 21)),
                                                   [int(rng.integers(0, 8)) if rng.random() < 0.7 else ri(16) for _ in range(16)],
                                                   *[[rf() for _ in range(16)] for _ in range(3)])

    out = {"packets_fuzzed": 0, "exceptions": 0, "messages_bad": 0, "nonfinite_fused": 0, "out_of_bound_fused": 0, "cycles": 0,
           "decoder_drops": {}, "gateway_drops": {}}
    for r in range(rounds):
        stream = list(base)
        for _ in range(events):
            kind = rng.integers(4)
            if kind == 0:
                data = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
            elif kind in (1, 2):
                pkt = bytearray(base[int(rng.integers(len(base)))][1])
                if kind == 1:
                    for _ in range(int(rng.integers(1, 5))):
                        b = int(rng.integers(8 * len(pkt)))
                        pkt[b // 8] ^= 1 << (b % 8)
                    data = bytes(pkt)
                else:
                    data = bytes(pkt[: int(rng.integers(len(pkt)))])
            else:
                try:
                    data = bytes(crafted().pack(encoder(int(rng.choice([1, 2, 3, 7, 200])), int(rng.choice([1, 1, 191])))))
                except (struct.error, OverflowError, ValueError):
                    continue
            pos = int(rng.integers(len(stream) + 1))
            stream.insert(pos, (stream[min(pos, len(stream) - 1)][0], data))
            out["packets_fuzzed"] += 1
        dec = Decoder(own_sysid=255)
        gw = Gateway(GatewayConfig(origin=ORIGIN if r % 2 else None, sysids=(1, 2, 3) if r % 2 else None, admit_after_s=0.0))
        bound = gw.cfg.max_own_distance_m + gw.cfg.max_claim_distance_m + 400.0
        try:
            cycles = []
            for t, data in stream:
                for msg in dec.feed(data, datagram=True):
                    cycles.extend(gw.handle(msg, t))
        except Exception:  # counted: the figure must be 0
            out["exceptions"] += 1
            continue
        out["cycles"] += len(cycles)
        out["messages_bad"] += gw.counters["messages_bad"]
        for cy in cycles:
            has = np.isfinite(cy.reference).all(-1)
            out["nonfinite_fused"] += int((~np.isfinite(cy.fused[:, has])).sum())
            out["out_of_bound_fused"] += int((np.abs(cy.fused[:, has]) > bound).sum())
        for k, v in dec.counters.items():
            if k.startswith("drop_") and v:
                out["decoder_drops"][k] = out["decoder_drops"].get(k, 0) + v
        for k in ("chunks_bad", "chunks_mismatch", "chunks_duplicate", "chunks_bad_time", "claims_nan", "claims_too_far",
                  "claims_unknown_entity", "positions_no_fix", "positions_absurd", "fields_nan", "homes_invalid", "telemetry_not_autopilot"):
            if gw.counters[k]:
                out["gateway_drops"][k] = out["gateway_drops"].get(k, 0) + gw.counters[k]
    return out


def verdicts(ticks: int, sizes: tuple[int, ...]) -> list[dict]:
    from bridge_harness import honest_rows, truth_at
    from test_bridge_reliability import ATTACKS, LMS
    from bridge.gateway import Gateway, GatewayConfig
    from bridge_harness import ORIGIN, run, sitl_traffic
    from sim.attacks import AttackConfig
    from sim.sitl import SitlConfig

    rows = []
    for n in sizes:
        for frac in (0.2, 0.4, 0.6):
            k = int(round(frac * n))
            liars = tuple(range(2, 2 + k))
            for name, atk in ATTACKS.items():
                cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=LMS, byzantine=liars, attack=AttackConfig(atk, malicious=tuple(s - 1 for s in liars)))
                msgs, truth, _ = sitl_traffic(cfg, ticks)
                gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
                cycles = run(gw, msgs)
                honest = set(range(1, n + 1)) - set(liars)
                false = sum(len({s for s, f in zip(cy.sysids, cy.suspects) if f} & honest) for cy in cycles)
                err = []
                for cy in cycles[len(cycles) // 2:]:
                    tr = truth_at(truth, cy.time_boot_ms)
                    ent = [(0, s) for s in range(1, n + 1)] + [(1, j) for j in range(len(LMS))]
                    ei = cy.entity_index()
                    cols = [ei[e] for e in ent if e in ei]
                    want = tr[[i for i, e in enumerate(ent) if e in ei]]
                    h = honest_rows(cy, liars)
                    err.append(float(np.nanmedian(np.linalg.norm(cy.fused[h][:, cols] - want[None], axis=-1))))
                named = sorted(s for s, f in zip(cycles[-1].sysids, cycles[-1].suspects) if f)
                rows.append({"n": n, "liars_pct": int(100 * k / n), "attack": name, "cycles": len(cycles),
                             "trusted_pct": round(100.0 * sum(cy.trusted for cy in cycles) / max(1, len(cycles)), 1),
                             "false_suspects": false, "named_last": named, "liars": list(liars),
                             "honest_err_median_m": round(float(np.median(err)), 4) if err else None,
                             "verdict_last": cycles[-1].verdict[:80] if cycles else None})
                print(f"  verdict N={n} {rows[-1]['liars_pct']}% {name}: trusted {rows[-1]['trusted_pct']}%, false suspects {false}, "
                      f"named {named}, err {rows[-1]['honest_err_median_m']} m", file=sys.stderr)
    return rows


def junk_and_inventions() -> dict:
    import test_bridge_reliability as R
    from bridge.gateway import Gateway, GatewayConfig
    from bridge_harness import ORIGIN, PEER, m, run, sitl_traffic, wire
    from sim.sitl import SitlConfig

    out = {}
    cfg = SitlConfig(n_vehicles=3, landmarks_ned_m=R.LMS)
    msgs, _, _ = sitl_traffic(cfg, 60)
    for mode, kw in (("roster", {"sysids": (1, 2, 3)}), ("behaviour", {"admit_after_s": 1.0})):
        clean = run(Gateway(GatewayConfig(origin=ORIGIN, **kw)), msgs)
        gw = Gateway(GatewayConfig(origin=ORIGIN, **kw))
        forged = R._invented(msgs, (10, 11, 12, 13))
        att = run(gw, forged)
        same = len(att) == len(clean) and all(np.array_equal(a.fused, b.fused) for a, b in zip(clean, att))
        out[f"invented_{mode}"] = {"messages_sent": len(forged) - len(msgs), "admitted": [s for s in (10, 11, 12, 13) if s in gw.members()],
                                   "fused_identical_to_clean": same, "honest_named": sum(bool(cy.suspects.any()) for cy in att)}
    n = 20
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=R.LMS)
    msgs, _, _ = sitl_traffic(cfg, 30)
    clean = run(Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1)))), msgs)
    z = [0.0] * 16
    junk, sent = [], 0
    for t, msg in msgs:
        junk.append((t, msg))
        if msg.get_msgId() == PEER and msg.get_srcSystem() == 4 and msg.entity_kind == 0 and msg.chunk == 0:
            tb = msg.time_boot_ms
            for j in (m.MAVLink_swarm_peer_report_message(tb, 0, 0, 255, 16, [1] * 16, z, z, z),
                      m.MAVLink_swarm_peer_report_message(tb, 0, 3, 2, 4, [1] * 16, z, z, z),
                      m.MAVLink_swarm_peer_report_message(tb + 7, 0, 0, 2, 7, [1] * 16, z, z, z),
                      m.MAVLink_swarm_peer_report_message(tb, 0, 2, 3, 4, [1] * 16, [99.0] * 16, z, z),
                      m.MAVLink_swarm_peer_report_message(tb, 0, 0, 2, 16, list(range(1, 17)), [55.0] * 16, z, z),
                      m.MAVLink_swarm_peer_report_message(tb + 3_600_000, 0, 0, 2, 16, [1] * 16, z, z, z),
                      *[m.MAVLink_swarm_peer_report_message(tb + 20 + k, 0, 0, 2, 16, [1] * 16, [77.0] * 16, z, z) for k in range(6)]):
                junk.append((t, wire(j, 4)))
                sent += 1
    gw = Gateway(GatewayConfig(origin=ORIGIN, sysids=tuple(range(1, n + 1))))
    att = run(gw, junk)
    out["junk_chunks"] = {"sent": sent, "fused_identical_to_clean": len(att) == len(clean) and all(np.array_equal(a.fused, b.fused) for a, b in zip(clean, att)),
                          "honest_named": sum(bool(cy.suspects.any()) for cy in att),
                          "counted": {k: gw.counters[k] for k in ("chunks_bad", "chunks_mismatch", "chunks_duplicate", "chunks_bad_time", "chunks_no_slot")}}
    return out


def failsafe() -> dict:
    import test_bridge_failsafe as F

    out = {}
    ls, ctl = F._flying()
    ls.run_until(ls.t + 1.0)
    t0 = ls.t
    last_rx = t0
    ls.silent = True
    ls.run_until(t0 + 6.0)
    hold, stop = F._events(ctl, "hold"), F._events(ctl, "stream_stopped")
    loiter = {}
    out["silent_input"] = {"input_lost_at_s": round(last_rx, 3), "hold_after_s": {s: round(hold[s] - t0, 3) for s in hold},
                           "stream_stop_after_s": {s: round(stop[s] - t0, 3) for s in stop},
                           "px4_offboard_failsafes": [v.counters["offboard_failsafes"] for v in ls.sw.vehicles],
                           "modes_after": [(v.main_mode, v.sub_mode) for v in ls.sw.vehicles]}
    del loiter
    ls, ctl = F._flying()
    t0 = ls.t + 0.5
    ls.run_until(t0)
    ls.mute.add(2)
    ls.run_until(t0 + 4.0)
    hold, stop = F._events(ctl, "hold"), F._events(ctl, "stream_stopped")
    out["stale_telemetry_vehicle_2"] = {"held": sorted(hold), "hold_after_s": round(hold.get(2, math.nan) - t0, 3),
                                        "stream_stop_after_s": round(stop.get(2, math.nan) - t0, 3),
                                        "others_phase": {s: ctl.phase(s) for s in (1, 3)}}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer fuzz rounds and ticks")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t = time.perf_counter()
    res: dict = {"bench": "reliability", "quick": args.quick, "seed": args.seed}
    print("fuzz ...", file=sys.stderr)
    res["fuzz"] = fuzz(20 if args.quick else 100, 40, args.seed)
    print(f"  {res['fuzz']['packets_fuzzed']} packets fuzzed, exceptions {res['fuzz']['exceptions']}", file=sys.stderr)
    print("majority verdict ...", file=sys.stderr)
    res["verdict"] = verdicts(20 if args.quick else 60, (5,) if args.quick else (5, 10))
    res["false_suspects_total"] = sum(r["false_suspects"] for r in res["verdict"])
    print("junk chunks and invented sysids ...", file=sys.stderr)
    res["membership_and_reassembly"] = junk_and_inventions()
    print("fly fail-safes (simulated time) ...", file=sys.stderr)
    res["failsafe"] = failsafe()
    res["identity_registry"] = _has_identity()
    res["wall_s"] = round(time.perf_counter() - t, 1)
    res["units"] = {"*_after_s": "simulated seconds after the input was lost", "honest_err_median_m": "m", "trusted_pct": "% of cycles"}
    print(json.dumps(res))


def _has_identity() -> bool:
    from bridge.gateway import Edge, Gateway, GatewayConfig

    return getattr(Edge(["udpin://127.0.0.1:0"], Gateway(GatewayConfig())), "identity", None) is not None


if __name__ == "__main__":
    main()
