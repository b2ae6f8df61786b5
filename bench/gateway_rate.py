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
    python bench/gateway_rate.py --web --quick  # the live map's cost: cycles/s with and without a connected page
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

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


# ---- --web: the live map's cost (bridge/web.py) -------------------------------------------------------------------

_SSE_CLIENT = r"""
import json, signal, socket, sys
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
s.sendall(b"GET /events HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")  # HTTP/1.0: the stream as sent, no chunking
n, buf = 0, b""
signal.signal(signal.SIGTERM, lambda *a: (print(n, flush=True), sys.exit(0)))
while True:
    d = s.recv(1 << 16)
    if not d:
        break
    buf += d
    while b"\n\n" in buf:
        ev, buf = buf.split(b"\n\n", 1)
        if ev.startswith(b"event: frame"):
            json.loads(ev.split(b"data: ", 1)[1])  # what a page does with each frame
            n += 1
print(n, flush=True)
"""


def _web_round(pkts: list[tuple[float, bytes]], origin, n: int, server: Any = None) -> tuple[float, int, int]:
    """Feed the packets through Decoder + Gateway as the Edge does (and, with ``server``, the live map's feed as an
    Edge controller: ``handle`` per message, ``tick`` between datagrams); returns (wall s, cycles, frames made)."""
    from bridge.gateway import Gateway, GatewayConfig
    from bridge.links import Decoder

    dec = Decoder()
    gw = Gateway(GatewayConfig(origin=origin, sysids=tuple(range(1, n + 1))))
    feed = server.feed(gw) if server is not None else None
    f0 = feed.frames if feed is not None else 0
    cycles = 0
    t0 = time.perf_counter()
    for k, (t, data) in enumerate(pkts):
        for msg in dec.feed(data, datagram=True):
            cycles += len(gw.handle(msg, t))
            if feed is not None:
                feed.handle(msg, t)
        if feed is not None and k % 8 == 0:
            feed.tick(t)
    return time.perf_counter() - t0, cycles, (feed.frames - f0) if feed is not None else 0


def web_section(quick: bool, n: int = 5) -> dict:
    """``--web``: fused cycles/s of the gateway alone vs with the live map serving one connected page (a client in
    another process that reads the event stream and parses every frame, as a page does), interleaved rounds over the
    same bytes; median and range; ratio = with page / alone."""
    import statistics
    import subprocess
    import sys

    from bridge.web import MapServer, WebConfig

    pkts, _, origin = make_bytes(n, 60 if quick else 300)
    srv = MapServer(WebConfig(port=0, snapshot_hz=10.0))
    srv.start()
    client = subprocess.Popen([sys.executable, "-c", _SSE_CLIENT, str(srv.port)], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while srv.counters["events_clients"] < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        if srv.counters["events_clients"] < 1:
            raise RuntimeError("the page (event-stream client) did not connect")
        _web_round(pkts[: len(pkts) // 4], origin, n)  # warm-up (the compiled kernels)
        alone, page, frames = [], [], 0
        for r in range(3 if quick else 5):
            for mode in (("alone", "page") if r % 2 == 0 else ("page", "alone")):
                wall, cyc, fr = _web_round(pkts, origin, n, srv if mode == "page" else None)
                (page if mode == "page" else alone).append(cyc / wall)
                frames += fr
        feed = srv.feed()
    finally:
        client.terminate()
        out, _ = client.communicate(timeout=30)
        srv.close()
    got = int(out.split()[-1]) if out.split() else 0

    def stat(v: list[float]) -> dict:
        return {"median": round(statistics.median(v), 1), "min": round(min(v), 1), "max": round(max(v), 1)}

    return {"vehicles": n, "landmarks": n, "unit": "fused cycles/s", "baseline": "the same gateway loop without the live map",
            "alone": stat(alone), "with_page": stat(page), "ratio_with_page_to_alone": round(statistics.median(page) / statistics.median(alone), 4),
            "frames_made": frames, "frames_received_by_page": got, "frame_build_ms_mean": round(1e3 * feed.frame_s / max(feed.frames, 1), 4),
            "snapshot_hz": 10.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cycles (fast)")
    ap.add_argument("--web", action="store_true", help="only the live map's section: cycles/s with and without a connected page")
    ap.add_argument("--sizes", default="4,9,16,32", help="comma-separated N")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many timings")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.web:
        print(json.dumps({"bench": "gateway_rate.web", "quick": args.quick, "torch_threads": torch.get_num_threads(),
                          "results": web_section(args.quick)}))
        return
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
