"""Gateway throughput: SWARM_PEER_REPORTs fused per second at N in {4, 9, 16, 32} vehicles.

The bytes are real: the project's SITL state machines (``sim.sitl.Swarm``, N vehicles,
N landmarks, 40 % liars under the paper's bias) tick socket-free and every message is
encoded per vehicle with pymavlink. Two timings of the same bytes, in one run:

- baseline: pymavlink parsing alone (a robust-parsing dialect parser, one
  ``parse_buffer`` per packet, what any MAVLink consumer pays);
- gateway: :class:`bridge.links.Decoder` (same parsing + drop checks) + :class:`bridge.gateway.Gateway`
  (reassembly, own-position extrapolation, geometric median, state update, mean
  baseline, residual scoring) with the default config.

A "report" is one vehicle's complete report cycle (all its chunks of both kinds).
Figures: reports/s for both, their ratio, and the gateway's mean fusion time per cycle.

    python bench/gateway_rate.py --quick      # ~20-40 s on a loaded 2-core machine
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def make_bytes(n: int, cycles: int, seed: int = 0) -> tuple[list[tuple[float, bytes]], int, tuple[float, float, float]]:
    """``(t, packet)`` for ``cycles`` report cycles of an N-vehicle swarm, the number of reports, and the home."""
    from bridge.links import dialect
    from sim.attacks import AttackConfig, BiasAttack
    from sim.sitl import SitlConfig, Swarm

    m = dialect()
    g = torch.Generator().manual_seed(seed)
    lms = tuple(tuple(float(v) for v in row) for row in torch.cat([(torch.rand(n, 2, generator=g) * 2 - 1) * 10.0, torch.full((n, 1), -2.5)], 1))
    k = int(0.4 * n + 0.5)
    liars = tuple(range(2, 2 + k))
    cfg = SitlConfig(n_vehicles=n, landmarks_ned_m=lms, byzantine=liars, attack=AttackConfig(BiasAttack(), malicious=tuple(s - 1 for s in liars)),
                     seed=seed, peer_report_rate_hz=10.0, telemetry_rate_hz=20.0)
    sw = Swarm(cfg)
    encs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(n)]
    out: list[tuple[float, bytes]] = []
    reports = 0
    for step in range(2 * cycles):
        t = step * 0.05
        for i, msg in sw.tick(t):
            out.append((t, bytes(msg.pack(encs[i]))))
            encs[i].seq = (encs[i].seq + 1) % 256
        if step % 2 == 0:
            reports += n
    return out, reports, (cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)


def time_parse(pkts: list[tuple[float, bytes]]) -> float:
    from bridge.links import dialect

    m = dialect()
    p = m.MAVLink(None, srcSystem=255, srcComponent=190)
    p.robust_parsing = True
    t0 = time.perf_counter()
    for _, data in pkts:
        p.parse_buffer(data)
    return time.perf_counter() - t0


def time_gateway(pkts: list[tuple[float, bytes]], origin, n: int) -> tuple[float, int, float]:
    from bridge.gateway import Gateway, GatewayConfig
    from bridge.links import Decoder

    dec = Decoder()
    gw = Gateway(GatewayConfig(origin=origin, sysids=tuple(range(1, n + 1))))  # the roster (no admission delay)
    fuse_s = 0.0
    cycles = 0
    orig = gw._fuse

    def timed(now: float):
        nonlocal fuse_s, cycles
        t = time.perf_counter()
        r = orig(now)
        fuse_s += time.perf_counter() - t
        cycles += len(r)
        return r

    gw._fuse = timed  # type: ignore[method-assign]  (measurement hook)
    t0 = time.perf_counter()
    for t, data in pkts:
        for msg in dec.feed(data, datagram=True):
            gw.handle(msg, t)
    return time.perf_counter() - t0, cycles, fuse_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cycles (fast)")
    ap.add_argument("--sizes", default="4,9,16,32", help="comma-separated N")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many timings")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from rich.progress import Progress

    sizes = [int(s) for s in args.sizes.split(",")]
    cycles = 30 if args.quick else 200
    results = {}
    with Progress(transient=True) as prog:
        task = prog.add_task("gateway_rate", total=len(sizes))
        for n in sizes:
            pkts, reports, origin = make_bytes(n, cycles)
            parse_s = min(time_parse(pkts) for _ in range(args.repeats))
            runs = [time_gateway(pkts, origin, n) for _ in range(args.repeats)]
            gw_s, n_cycles, fuse_s = min(runs, key=lambda r: r[0])
            results[f"N{n}"] = {
                "packets": len(pkts),
                "reports": reports,
                "gateway_reports_per_s": round(reports / gw_s, 1),
                "pymavlink_parse_reports_per_s": round(reports / parse_s, 1),
                "ratio_gateway_to_parse": round(parse_s / gw_s, 4),
                "gateway_fuse_ms_per_cycle": round(1e3 * fuse_s / max(n_cycles, 1), 3),
                "cycles_fused": n_cycles,
            }
            prog.advance(task)
    print(json.dumps({"bench": "gateway_rate", "quick": args.quick, "unit": "reports/s (fuse: ms per cycle)",
                      "baseline": "pymavlink parse_buffer of the same bytes", "torch_threads": torch.get_num_threads(),
                      "results": results}))


if __name__ == "__main__":
    main()
